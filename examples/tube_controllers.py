"""The three controllers on the paper's extreme lane change; a more conservative statistic of
W_phys (q95 instead of the default q90) widens the tube beyond the corridor at N_p."""

import tubempc


def main() -> None:
    runs = [("std", {}), ("tube", {}), ("tube", {"statistic": "q95"}), ("tube-dnn", {})]
    for name, options in runs:
        m = tubempc.run(name, "dlc-100-0.3", **options).metrics
        label = name + "".join(f" {k}={v}" for k, v in options.items())
        tube = ("" if m.tube is None else
                f", tube takes {m.tube.corridor_iN_frac:.0%} of the corridor at N_p")
        print(f"{label:18s} RMSE e_y {100 * m.rmse_e_y_m:.2f} cm, slack-free "
              f"{m.feasibility_rate:.0%} of steps{tube}")


if __name__ == "__main__":
    main()
