"""Studies behind the design decisions (docs/decisions.md), run from the repository root as
`python -m studies.NAME ...`; not part of the installed package. `handling` and `difficulty`
write, with `--write`, the measured tables the package reads (src/tubempc/data/)."""
