"""report.md of `reproduce`: Tables III-IV with the paper side by side, the headline, evidence."""

from __future__ import annotations

from collections.abc import Sequence

from matplotlib.figure import Figure

from tubempc.experiments.ablation import ablation_markdown, default_note
from tubempc.experiments.calibrate import calibration_markdown
from tubempc.experiments.config import ReproduceConfig
from tubempc.experiments.friction import friction_markdown
from tubempc.experiments.plots import tightening_share, tracking_figure
from tubempc.experiments.prediction import prediction_markdown
from tubempc.experiments.tables import COMPONENTS, PAPER_REDUCTION_PCT, cell
from tubempc.sim.closed_loop import SimResult
from tubempc.sim.scenarios import get_scenario

CONTROLLERS = ("std", "tube", "tube-dnn")
TITLES = {"std": "Std MPC", "tube": "Tube-MPC", "tube-dnn": "Tube-DNN-MPC"}
PAPER: dict[str, dict[str, dict[str, float]]] = {  # Tables III-IV of the paper (SI units)
    "dlc-80-0.85": {
        "std": {"rmse_e_y_m": 0.0970, "max_e_y_m": 0.2006, "rmse_e_phi_rad": 0.0084,
                "step_time_mean_ms": 6.45},
        "tube": {"rmse_e_y_m": 0.1023, "max_e_y_m": 0.2049, "rmse_e_phi_rad": 0.0089,
                 "step_time_mean_ms": 9.97},
        "tube-dnn": {"rmse_e_y_m": 0.0288, "max_e_y_m": 0.0665, "rmse_e_phi_rad": 0.0011,
                     "step_time_mean_ms": 24.02},
    },
    "dlc-100-0.3": {
        "std": {"rmse_e_y_m": 0.3315, "max_e_y_m": 0.7746, "rmse_e_phi_rad": 0.0508,
                "step_time_mean_ms": 5.81},
        "tube": {"rmse_e_y_m": 0.2636, "max_e_y_m": 0.6747, "rmse_e_phi_rad": 0.0190,
                 "step_time_mean_ms": 10.36},
        "tube-dnn": {"rmse_e_y_m": 0.1272, "max_e_y_m": 0.3026, "rmse_e_phi_rad": 0.0095,
                     "step_time_mean_ms": 25.15},
    },
}
MATCHED = {"paper-80-0.85": "dlc-80-0.85", "paper-100-0.3": "dlc-100-0.3"}  # same condition


HEADLINE = "reduction of the lateral RMSE, Tube-DNN-MPC vs Tube-MPC"


def reduction_text(pct: float) -> str:
    """A headline number as the report, README and CLI all write it: `reduction_vs_tube_pct`
    = 100 (1 - RMSE_tube-dnn / RMSE_tube) [%], positive when the Tube-DNN-MPC's is smaller."""
    return f"{pct:.1f} %"


def paper_condition(scenario: str) -> str:
    """The paper's table a scenario is compared with (a matched one: its condition's)."""
    return MATCHED.get(scenario, scenario)
TABLE_ROWS = (  # key, label, scale; the first four are the paper's rows
    ("rmse_e_y_m", "RMSE e_y (10^-2 m)", 100.0),
    ("max_e_y_m", "Max e_y (10^-2 m)", 100.0),
    ("rmse_e_phi_rad", "RMSE e_phi (10^-2 rad)", 100.0),
    ("step_time_mean_ms", "Avg. time (ms)", 1.0),
    ("rmse_e_y_cg_m", "RMSE e_y CG (10^-2 m)", 100.0),
    ("max_e_y_cg_m", "Max e_y CG (10^-2 m)", 100.0),
    ("step_time_p50_ms", "time p50 (ms)", 1.0),
    ("step_time_p99_ms", "time p99 (ms)", 1.0),
    ("steering_rate_rms_rad_s", "steering rate RMS (rad/s)", 1.0),
)
COUNT_ROWS = ("diverged", "feasibility_rate", "tube_containment", "slack_steps", "violation_steps",
              "fallback_steps", "infeasible_steps", "clipped_steps", "floored_steps")
TABLE_NAMES = {"dlc-80-0.85": "Table III", "dlc-100-0.3": "Table IV",
               "paper-80-0.85": "Table III, difficulty matched",
               "paper-100-0.3": "Table IV, difficulty matched"}


def figure_for(results: Sequence[SimResult], scenario: str) -> Figure:
    """Fig. 2 / Fig. 3 of the paper: the three controllers overlaid, with their tubes."""
    sc = get_scenario(scenario)
    name = {"dlc-80-0.85": "Fig. 2", "dlc-100-0.3": "Fig. 3"}.get(scenario, scenario)
    return tracking_figure(results, f"{name}: {sc.speed_kmh:.0f} km/h, mu = {sc.mu} "
                                    "(Std MPC, Tube-MPC, Tube-DNN-MPC)")


def _scenario_table(sid: str, ours: dict, paper: dict, peers: Sequence[str]) -> list[str]:
    sc = get_scenario(sid)
    title = TABLE_NAMES.get(sid, sid)
    # extra ones last; the peers have their own table
    columns = [*CONTROLLERS, *(c for c in ours if c not in CONTROLLERS and c not in peers)]
    lines = [f"## {title}: {sc.speed_kmh:.0f} km/h, mu = {sc.mu} (`{sid}`)", "",
             "Ours (paper's value in brackets; rows without brackets are ours only).", "",
             "| Metric | " + " | ".join(TITLES.get(c, f"`{c}`") for c in columns) + " |",
             "|---|" + "---:|" * len(columns)]
    for key, label, scale in TABLE_ROWS:
        cells = [cell(ours[c].get(key), scale, paper.get(c, {}).get(key)) for c in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for key in COUNT_ROWS:
        cells = []
        for c in columns:
            v = ours[c].get(key)
            cells.append("-" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v)))
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return lines + [""]


def _claims(doc: dict) -> list[str]:
    lines = ["## The paper's claims on our plant", ""]
    for sid, by in doc["scenarios"].items():
        dnn = by["tube-dnn"]
        for key, label in (("rmse_e_y_m", "RMSE e_y"), ("max_e_y_m", "max e_y"),
                           ("rmse_e_phi_rad", "RMSE e_phi")):
            beats = all(dnn[key] < by[c][key] for c in ("std", "tube"))
            lines.append(f"- `{sid}`: Tube-DNN-MPC beats both baselines on {label}: "
                         f"**{'yes' if beats else 'no'}** (Std {100 * by['std'][key]:.2f}, "
                         f"Tube {100 * by['tube'][key]:.2f}, Tube-DNN {100 * dnn[key]:.2f})")
    lines.append("")
    return lines


def smaller_than_full(config: ReproduceConfig) -> list[str]:
    """What of `config` is smaller than the full reproduction's (e.g. `--quick`)."""
    full = ReproduceConfig()
    return [f"{label} {ours} (full: {theirs})" for label, ours, theirs in (
        ("episodes", config.data.episodes, full.data.episodes),
        ("W_phys episodes", config.data.w_phys_episodes, full.data.w_phys_episodes),
        ("epochs", config.train.epochs, full.train.epochs)) if ours < theirs]


def report_markdown(doc: dict, config: ReproduceConfig) -> str:
    """The whole report.md; a run smaller than the full one opens with a banner saying so."""
    smaller = smaller_than_full(config)
    banner = [f"> **Smoke test, not results**: {', '.join(smaller)}. These numbers check that "
              "the pipeline runs; the full run (`tubempc reproduce`, committed in "
              "docs/reproduction/) is the one to read.", ""] if smaller else []
    lines = ["# Reproduction of Tables III-IV (He and Zheng, Learning-Augmented Tube MPC)", "",
             *banner,
             f"Plant: `{config.plant}` (`tubempc plants`; docs/method.md); training at most "
             f"{config.train.epochs} epochs (early stopping after {config.train.patience} "
             "without a better validation loss; the best epoch is kept) on "
             f"{config.data.episodes} episodes (seed {config.data.seed}); tube "
             f"statistic `{doc['statistic']}`; code `{doc['hashes']['code'][:12]}`.", "",
             "The same pipeline on the other plants: `tubempc reproduce --plant NAME`; the "
             "committed runs are docs/reproduction/ (`two-track`) and "
             "docs/reproduction-commonroad-std/ (CommonRoad's single-track drift model).", ""]
    if "calibration" in doc:
        lines += [*calibration_markdown(doc["calibration"]).splitlines(), ""]
    peers = doc["peers"]["controllers"][len(CONTROLLERS):]
    for sid in doc["scenarios"]:
        lines += _scenario_table(sid, doc["scenarios"][sid], doc["paper"].get(sid, {}), peers)
    lines += [f"## Headline: {HEADLINE}", "", "Positive: the Tube-DNN-MPC's error is the "
              "smaller one (the paper's sign; README and the CLI print the same numbers).", "",
              "| scenario | ours | paper |", "|---|---:|---:|"]
    for sid, red in doc["reduction_vs_tube_pct"].items():
        paper = PAPER_REDUCTION_PCT.get(paper_condition(sid))
        lines.append(f"| `{sid}` | {reduction_text(red)} | "
                     + ("-" if paper is None else reduction_text(paper)) + " |")
    lines += ["", "`tube-dnn` above is the paper's Tube-DNN-MPC with one default beyond the "
              "paper, as the Tube-MPC's: each bound's tightening is cut where the tube stops "
              "fitting half the bound (`fit_share = 0.5`), chosen on a tuning grid by a rule "
              "written before the run (docs/method.md); `tube-dnn-paper` is the paper's, "
              "uncut" + default_note(doc) + ".", ""]
    lines += _claims(doc)
    lines += _peers_markdown(doc)
    if "prediction_error" in doc:
        lines += prediction_markdown(doc["prediction_error"])
    lines += _severity_markdown(doc)
    lines += friction_markdown(doc)
    lines += _envelope_markdown(doc)
    lines += _evidence(doc)
    lines += tube_markdown(doc)
    if "ablation" in doc:
        lines += ablation_markdown(doc)  # the ablation's own section
    lines += ["## Run", "", "| stage | seconds |", "|---|---:|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in doc["stage_seconds"].items()]
    lines += ["", f"Reused from the cache: {', '.join(doc['cached_stages']) or 'nothing'}. "
              f"Peak memory {doc['peak_rss_mb']:.0f} MB. Versions: "
              + ", ".join(f"{k} {v}" for k, v in doc["versions"].items()) + ".", ""]
    return "\n".join(lines)


def _peers_markdown(doc: dict) -> list[str]:
    """The peers beside the paper's three on every scenario, and where each fails first."""
    peers = doc["peers"]
    names = peers["controllers"]
    lines = ["## Peers: the controllers a user would pick instead", "",
             "Pure pursuit, Stanley, a preview LQR and a nonlinear MPC (docs/method.md, "
             "\"Peers\"; gains chosen on the tuning scenarios by the rule written there) on the "
             "same plant and scenarios as the paper's three. Errors in cm; `viol.`: steps outside "
             "the corridor or yaw-rate bound; `d`: the run diverged.", ""]
    for sid, by in peers["scenarios"].items():
        sc = get_scenario(sid)
        lines += [f"### `{sid}` ({sc.speed_kmh:.0f} km/h, mu {sc.mu})", "",
                  "| controller | RMSE e_y | max e_y | RMSE CG | max CG | viol. | fallbacks "
                  "| p50 [ms] | p99 [ms] |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for name in names:
            if name not in by:
                continue
            m = by[name]
            lines.append(f"| {TITLES.get(name, f'`{name}`')}{' d' if m['diverged'] else ''} "
                         f"| {100 * m['rmse_e_y_m']:.2f} | {100 * m['max_e_y_m']:.2f} "
                         f"| {100 * m['rmse_e_y_cg_m']:.2f} | {100 * m['max_e_y_cg_m']:.2f} "
                         f"| {m['violation_steps']} | {m['fallback_steps']} "
                         f"| {m['step_time_p50_ms']:.3f} | {m['step_time_p99_ms']:.3f} |")
        lines.append("")
    fails = peers["fails_at"]
    if fails:
        conds = list(fails)
        lines += ["Where each first fails on the severity curves (a hard-constraint violation "
                  "or a divergence; `never`: not in the range):", "",
                  "| controller | " + " | ".join(f"`{c}`" for c in conds) + " |",
                  "|---|" + "---:|" * len(conds)]
        for name in names:
            cells = ["not run" if name not in fails[c] else "never" if fails[c][name] is None
                     else f"{fails[c][name]:.2f}" for c in conds]
            lines.append(f"| {TITLES.get(name, f'`{name}`')} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _severity_markdown(doc: dict) -> list[str]:
    """The severity curves: RMSE e_y (preview / CG) at a few severities, and where each
    controller first violates a hard constraint or diverges (fig4.png has every point)."""
    from tubempc.experiments.severity import first_failure

    lines = ["## Severity curves (fig4.png)", "",
             "Each lane change at the severity in the column (the share of the measured steady "
             "limit its peak v^2 kappa asks for; above 1.0 more than the car can hold), every "
             "controller on the same plant. Cells: RMSE e_y at the preview point / at the CG "
             "[cm]; `d` marks a run that diverged (its errors are over the steps it ran). "
             "\"fails at\": the lowest severity with a hard-constraint violation or a "
             "divergence.", ""]
    for cond, by in doc["severity_curves"].items():
        sev = [p["severity"] for p in next(iter(by.values()))]
        shown = [i for i, v in enumerate(sev) if round(v * 20) % 2 == 0 or len(sev) <= 6]
        lines += [f"### `{cond}`", "",
                  "| controller | " + " | ".join(f"{sev[i]:.2f}" for i in shown)
                  + " | fails at |", "|---|" + "---:|" * (len(shown) + 1)]
        for name, points in by.items():
            cells = [f"{100 * points[i]['rmse_e_y_m']:.1f} / "
                     f"{100 * points[i]['rmse_e_y_cg_m']:.1f}"
                     + (" d" if points[i]["diverged"] else "") for i in shown]
            fail = first_failure(points)
            lines.append(f"| {TITLES.get(name, name)} | " + " | ".join(cells)
                         + f" | {'-' if fail is None else f'{fail:.2f}'} |")
        lines.append("")
    return lines


def _envelope_markdown(doc: dict) -> list[str]:
    """How far each evaluation run leaves the training data's envelope."""
    env = doc["envelope"]
    lines = ["## Evaluation runs against the training envelope", "",
             f"Data envelope: {env['speed_kmh'][0]:g}-{env['speed_kmh'][1]:g} km/h, mu "
             f"{env['mu'][0]:g}-{env['mu'][1]:g}, severity {env['severity'][0]:g}-"
             f"{env['severity'][1]:g}, paths {', '.join(env['kinds'])}; evaluation conditions "
             "held out (no episode within 3 km/h and 0.05 mu). Per run: the share of steps whose "
             "features (e_y, e_phi, v_y, r, commanded steering, v_x, mu) leave the box of the "
             "training features (0.5-99.5 % quantiles), and the largest excess in box widths.",
             "", "| scenario | controller | steps outside | largest excess |", "|---|---|---:|---|"]
    for sid, by in doc["envelope_exceedance"].items():
        for name, e in by.items():
            feature, excess = max(e["excess"].items(), key=lambda kv: kv[1])
            lines.append(f"| `{sid}` | {TITLES.get(name, name)} | {e['share_outside']:.2f} | "
                         + (f"{feature} {excess:.2f}" if excess > 0 else "none") + " |")
    return lines + [""]


def _evidence(doc: dict) -> list[str]:
    tr = doc["training"]
    lines = ["## Evidence: the residual, its error, the tubes", "",
             "One-step residual RMSE per component (held-out episodes):", "",
             "| split | predictor | " + " | ".join(COMPONENTS) + " |", "|---|---|---|---|---|---|"]
    for split, preds in tr.get("rmse", {}).items():
        for name, values in preds.items():
            lines.append(f"| {split} | {name} | " + " | ".join(f"{v:.3g}" for v in values) + " |")
    ol = tr.get("open_loop_rmse", {})
    lines += ["", f"{len(doc['w_err'])}-step open-loop prediction RMSE on test episodes: "
              + "; ".join(f"{k}: " + ", ".join(f"{v:.3g}" for v in vals)
                          for k, vals in ol.items()) + " (" + ", ".join(COMPONENTS) + ")", ""]
    lines += [f"Disturbance boxes at `{doc['statistic']}` (per step):", "",
              "| bound | " + " | ".join(COMPONENTS) + " | test coverage |",
              "|---|---|---|---|---|---|",
              "| W_phys | " + " | ".join(f"{v:.3g}" for v in doc["w_phys"]) + " | - |"]
    cov = tr.get("coverage_test", [])
    for i, row in enumerate(doc["w_err"]):
        c = f"{min(cov[i]):.2f}-{max(cov[i]):.2f}" if i < len(cov) else "-"
        lines.append(f"| W_err i = {i} | " + " | ".join(f"{v:.3g}" for v in row) + f" | {c} |")
    lines += ["", "Share of each bound the tube takes (reference speed; i = 1 and N_p):", "",
              "| scenario | controller | corridor i1 | corridor iN | yaw rate iN "
              "| steering iN | rate iN |", "|---|---|---:|---:|---:|---:|---:|"]
    for sid, by in doc["scenarios"].items():
        for c in ("tube", "tube-dnn"):
            m = by[c]
            lines.append(f"| `{sid}` | {TITLES[c]} | {m['corridor_tightening_i1_frac']:.2f} "
                         f"| {m['corridor_tightening_iN_frac']:.2f} "
                         f"| {m['yaw_rate_tightening_iN_frac']:.2f} "
                         f"| {m['steering_tightening_iN_frac']:.2f} "
                         f"| {m['rate_tightening_iN_frac']:.2f} |")
    return lines + [""]


TUBE_FIGURE = "tube-shares.png"  # `plots.tightening_share_figure` beside report.md
TUBE_CONTROLLERS = ("tube", "tube-dnn")


def tube_markdown(doc: dict) -> list[str]:
    """Per tube controller and scenario: feasibility, containment at i = 1, at N_p and over
    the horizon, floored and held steps, and the share of each bound the applied tube took at
    i = 1 and N_p (mean over the steps; the figure has every step)."""
    def cell(m: dict, key: str, fmt: str = ".2f") -> str:
        v = m.get(key)
        return "-" if v is None else (str(v) if isinstance(v, int) else format(v, fmt))

    def ends(m: dict, bound: str, index: str) -> str:
        share = tightening_share(m, bound, index)
        if not share.size:
            return "-"
        first = share[min(1, share.size - 1)] if index == "j" else share[0]  # j = 1, i = 1
        return f"{first:.2f} / {share[-1]:.2f}"

    lines = ["## The tube per controller and scenario", "",
             "Feasible: share of steps solved without slack; contained: the realised error "
             "in the predicted X~_i at i = 1, at N_p and at every i; held: steps at which a "
             "bound's tightening was held where the tube stopped fitting (docs/method.md, 'A "
             "tube that follows the plan and fits'); shares of each bound at the first and "
             f"last step, mean over the run (every step: `{TUBE_FIGURE}`).", "",
             "| scenario | controller | feasible | contained i = 1 / N / all | floored | held "
             "| corridor | yaw rate | steering | rate |", "|---|---|---:|---:|---:|---:|---:|"
             "---:|---:|---:|"]
    for sid, by in doc["scenarios"].items():
        for c in TUBE_CONTROLLERS:
            m = by.get(c)
            if m is None:
                continue
            lines.append(f"| `{sid}` | {TITLES[c]} | {cell(m, 'feasibility_rate', '.3f')} | "
                         f"{cell(m, 'tube_containment_i1')} / {cell(m, 'tube_containment_iN')}"
                         f" / {cell(m, 'tube_containment')} | {cell(m, 'floored_steps')} | "
                         f"{cell(m, 'tube_held_steps')} | {ends(m, 'corridor', 'i')} | "
                         f"{ends(m, 'yaw_rate', 'i')} | {ends(m, 'steering', 'j')} | "
                         f"{ends(m, 'rate', 'j')} |")
    return lines + [""]
