"""``python -m benchmarks``: run every benchmark and print its table."""

from __future__ import annotations

import platform
import time

from benchmarks import (
    bench_calibration,
    bench_carm,
    bench_carm_calibration,
    bench_cli,
    bench_live,
    bench_navigation,
    bench_phantom,
    bench_planning,
    bench_robot,
    bench_safety,
    bench_sensitivity,
    bench_sizing,
    bench_study,
    bench_uncertainty,
)


def main() -> None:
    print(
        f"# spine-nav benchmarks, {time.strftime('%Y-%m-%d')}, {platform.node()}, "
        f"{platform.processor() or platform.machine()}, Python {platform.python_version()}"
    )
    print("Medians of repeated runs; ratios against the peer measured in the same run.")
    bench_robot.run()
    bench_calibration.run()
    bench_uncertainty.run()
    bench_phantom.run()
    bench_phantom.morphometry_table()
    bench_carm.run()
    bench_carm_calibration.run()
    bench_navigation.run()
    bench_planning.run()
    bench_sizing.run()
    bench_safety.run()
    bench_study.run()
    bench_study.registration_comparison()
    bench_sensitivity.run()
    bench_live.run()
    bench_cli.run()


if __name__ == "__main__":
    main()
