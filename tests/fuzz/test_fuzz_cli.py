"""Fuzz: command lines of every sub-command, valid and invalid flags and values (numbers at
their extremes, NaN, inf, negative, huge, strings, files of the wrong kind), run in-process;
the property is `harness.run_cli`'s."""

from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz.harness import fuzz_settings, outputs_of, run_cli

NUMBERS = st.one_of(
    st.sampled_from(["nan", "NaN", "inf", "-inf", "1e9", "1e308", "1e309", "-1", "0", "-0",
                     "1e-320", "", " ", "abc", "0x10", "1_000", "\u0663", "1,5", "5e",
                     "True", "400", "1", "80", "0.5", "1.2", "2"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**30, 10**30).map(str),
    st.text(max_size=6))
INTEGERS = st.one_of(
    st.sampled_from(["-1", "0", "1", "2", "3", "64", "2.5", "1e3", "x", "", "99999999999999999999",
                     "\u0663"]),
    st.integers(-10**20, 10**20).map(str), st.text(max_size=4))
CONTROLLERS = st.sampled_from(["std", "tube", "tube-dnn", "tube-dnn-paper", "pure-pursuit",
                               "stanley", "preview-lqr", "tube-dnn+feedforward", "mpc", "",
                               "STD", "os:getcwd", "builtins:dict", "json:dumps", "math:nope",
                               "no_such_module:f", ":", "a:b:c",
                               "examples.own_controller:make_preview_lqr"])
SCENARIOS = st.sampled_from(["dlc-80-0.85", "dlc-100-0.3", "tune-dlc-60-0.5",
                             "tune-circle-80-0.6", "paper-100-0.3", "dlc-80-0.85-drop-0.3",
                             "nope", "", "dlc-80-0.85 ", "../dlc"])
PLANTS = st.sampled_from(["two-track", "commonroad-std", "nope", "", "os:getcwd",
                          "tests.sim.stub_plant:nothing"])
IN_FILES = st.sampled_from(["in/model.safetensors", "in/w_phys.json", "in/data.npz",
                            "in/config.toml", "in/grid.toml", "in/empty", "in/binary",
                            "in/folder", "in/nope.json", "/dev/null", "", "in"])
OUT_FILES = st.sampled_from(["out/a.json", "out/sub/b.npz", "in/folder", "/dev/null",
                             "/dev/null/x", "in/empty/x", "in/data.npz", "", "out"])
OUT_DIRS = st.sampled_from(["out/run", "out", "in/empty", "in/empty/sub", "/dev/null", "",
                            "in/model.safetensors"])
PLANT_PARAMS = st.one_of(st.sampled_from(["mass=1836", "mass=nan", "mass=-1", "m=1e300",
                                          "nope=1", "=1", "mass", "mass=", "inertia=inf",
                                          "delta_max=0", "C_f=5"]),
                         st.tuples(st.sampled_from(["mass", "l_f", "mf_C_y", "x"]),
                                   NUMBERS).map("=".join))
MU_PROFILES = st.one_of(st.sampled_from(["constant", "step:0.3", "step:0.3@mid",
                                         "patch:0.4@50+20", "ramp:0.2+30", "step:", "step:x",
                                         "patch:0.4@-5+1e9", "ramp:nan+1", "wave:1"]),
                        st.text(max_size=10))

SPEC = {  # flag -> strategy of its value (None: a switch)
    "simulate": {"--controller": CONTROLLERS, "--scenario": SCENARIOS, "--speed-kmh": NUMBERS,
                 "--mu": NUMBERS, "--severity": NUMBERS, "--model": IN_FILES,
                 "--w-phys": IN_FILES, "--seed": INTEGERS, "--plant": PLANTS,
                 "--plant-param": PLANT_PARAMS, "--json": OUT_FILES, "--out": OUT_DIRS,
                 "--mu-profile": MU_PROFILES,
                 "--mu-knowledge": st.sampled_from(["oracle", "stale", "estimated", "x"])},
    "bound": {"--out": OUT_FILES, "--seed": INTEGERS, "--workers": INTEGERS,
              "--episodes": INTEGERS, "--plant": PLANTS},
    "collect": {"--out": OUT_FILES, "--episodes": INTEGERS, "--seed": INTEGERS,
                "--workers": INTEGERS, "--plant": PLANTS},
    "train": {"--data": IN_FILES, "--out": OUT_FILES, "--epochs": INTEGERS, "--seed": INTEGERS,
              "--patience": INTEGERS, "--features": st.sampled_from(["paper", "mismatch", "x"]),
              "--plant": PLANTS, "--checkpoint-every": INTEGERS,
              "--checkpoint-seconds": INTEGERS, "--learned-plan-episodes": INTEGERS},
    "reproduce": {"--out": OUT_DIRS, "--quick": None, "--force": None, "--config": IN_FILES,
                  "--ablation": None, "--plant": PLANTS},
    "sweep": {"--grid": IN_FILES, "--out": OUT_DIRS,
              "--backend": st.sampled_from(["local", "ray", "x"]), "--workers": INTEGERS,
              "--address": st.text(max_size=6), "--report": OUT_DIRS},
    "scenarios": {}, "plants": {}, "controllers": {},
}
REQUIRED = {"simulate": ("--controller", "--scenario"), "bound": ("--out",),
            "collect": ("--out",), "train": ("--data", "--out")}
JUNK = st.sampled_from(["--bogus", "-x", "positional", "--", "--out=", "--help", "-h",
                        "--version", "--speed", "--SEED", "\x00", "é"])


@st.composite
def command_lines(draw):
    """A sub-command, usually its required flags, some optional ones, sometimes junk."""
    command = draw(st.sampled_from(sorted(SPEC)))
    argv = [command]
    flags = SPEC[command]
    for flag in sorted(flags):
        required = flag in REQUIRED.get(command, ())
        if draw(st.floats(0, 1)) < (0.9 if required else 0.3):
            argv.append(flag)
            if flags[flag] is not None:
                argv.append(draw(flags[flag]))
    if draw(st.floats(0, 1)) < 0.1:
        argv.insert(draw(st.integers(0, len(argv))), draw(JUNK))
    return argv


@fuzz_settings(300)
@given(argv=command_lines())
def test_every_command_line_exits_0_or_2_with_one_line_naming_the_input(sandbox, argv):
    if "--help" in argv or "-h" in argv:
        argv = [a for a in argv if a not in ("--help", "-h")] + ["--help"]
    run_cli(argv, sandbox, outputs_of(argv))


@fuzz_settings(60)
@given(speed=NUMBERS, mu=NUMBERS, severity=NUMBERS,
       controller=st.sampled_from(["std", "tube", "tube-dnn", "pure-pursuit", "stanley"]))
def test_simulate_numbers_at_their_extremes(sandbox, speed, mu, severity, controller):
    """The numbers that reach the scenario's geometry (the path's root finder) and the plant,
    with valid flags otherwise: refused by flag, or a (short) closed loop."""
    argv = ["simulate", "--controller", controller, "--scenario", "dlc-80-0.85",
            "--speed-kmh", speed, "--mu", mu, "--severity", severity, "--json", "out/m.json"]
    run_cli(argv, sandbox, ["out/m.json"])


VALID = {  # a command line of each sub-command that passes validation
    "simulate": ["simulate", "--controller", "std", "--scenario", "tune-dlc-60-0.5",
                 "--json", "out/m.json"],
    "bound": ["bound", "--out", "out/w.json", "--episodes", "2"],
    "collect": ["collect", "--out", "out/d.npz", "--episodes", "3"],
    "train": ["train", "--data", "in/data.npz", "--out", "out/m.safetensors", "--epochs", "1",
              "--learned-plan-episodes", "0"],
    "reproduce": ["reproduce", "--out", "out/r", "--config", "in/config.toml"],
    "sweep": ["sweep", "--grid", "in/grid.toml", "--out", "out/s"],
}


@st.composite
def one_bad_flag(draw):
    """A valid command line with one flag's value replaced (or added) by a fuzzed one."""
    command = draw(st.sampled_from(sorted(VALID)))
    argv = list(VALID[command])
    flag = draw(st.sampled_from(sorted(f for f, s in SPEC[command].items() if s is not None)))
    value = draw(SPEC[command][flag])
    if flag in argv:
        argv[argv.index(flag) + 1] = value
    else:
        argv += [flag, value]
    return argv, flag, value


@fuzz_settings(150)
@given(case=one_bad_flag())
def test_one_bad_flag_among_valid_ones_is_the_one_named(sandbox, case):
    """Refused, the message names that flag (as given or as its field) or its value."""
    argv, flag, value = case
    outcome = run_cli(argv, sandbox, outputs_of(argv))
    if outcome.code == 2:
        line = outcome.stderr.strip()
        named = {flag, flag.lstrip("-").replace("-", "_"), flag.lstrip("-")}
        if len(value) >= 2:
            named.add(value)
        assert any(n in line for n in named), (flag, value, line)
