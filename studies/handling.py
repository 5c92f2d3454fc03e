"""The default plant's handling limits: the largest steady lateral acceleration per mu.

`python -m studies.handling` prints the table (`tubempc.vehicle.handling`, an 80 km/h ramp
steer on the two-track plant); `--write` writes it to src/tubempc/data/handling_limits.json,
which `tubempc.sim.scenarios` reads (the path sizing and the severities rest on it). A test
re-measures two entries, so a plant change that moves them fails loudly.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from tubempc.experiments.artifacts import json_writer, write_all_atomic
from tubempc.vehicle.handling import MEASURE_MU, MEASURE_SPEED, max_steady_lateral_acceleration
from tubempc.vehicle.params import GRAVITY

LIMITS_FILE = Path(__file__).resolve().parents[1] / "src/tubempc/data/handling_limits.json"


def limits_doc() -> dict[str, object]:
    """The table as the data file holds it: mu (as text) -> [m/s^2], rounded to 0.1 mm/s^2."""
    return {"source": "python -m studies.handling --write", "plant": "two-track",
            "speed_kmh": round(MEASURE_SPEED * 3.6, 6),
            "max_lateral_acceleration_m_s2": {
                str(mu): round(max_steady_lateral_acceleration(mu), 4) for mu in MEASURE_MU}}


def main(argv: Sequence[str] | None = None) -> int:
    """Print the table; with --write, write the data file."""
    parser = argparse.ArgumentParser(prog="python -m studies.handling")
    parser.add_argument("--write", action="store_true", help=f"write {LIMITS_FILE.name}")
    args = parser.parse_args(argv)
    doc = limits_doc()
    table = doc["max_lateral_acceleration_m_s2"]
    assert isinstance(table, dict)
    for mu, a in table.items():
        print(f"mu {mu}: {a:.4f} m/s^2 ({a / (float(mu) * GRAVITY):.3f} mu g)")
    if args.write:
        write_all_atomic({LIMITS_FILE: json_writer(doc)})
        print(f"wrote {LIMITS_FILE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
