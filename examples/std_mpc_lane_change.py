"""Std MPC on the paper's conventional lane change, and the same with R_u = 0 for comparison."""

import tubempc
from tubempc.control import MPCWeights


def main() -> None:
    for label, options in (("paper cost (R_u = 1200)", {}),
                           ("no absolute-steering penalty", {"weights": MPCWeights(R_u=0.0)})):
        m = tubempc.run("std", "dlc-80-0.85", **options).metrics
        print(f"{label:30s} RMSE e_y {100 * m.rmse_e_y_m:.2f} cm (CG "
              f"{100 * m.rmse_e_y_cg_m:.2f} cm), max {100 * m.max_e_y_m:.2f} cm, "
              f"step p50 {m.step_time_p50_ms:.3f} ms")


if __name__ == "__main__":
    main()
