"""Robot kinematics benchmarks (issue 2): IK, FK, seeds, guide-tube solve, against peers."""

from __future__ import annotations

import contextlib
import time

import numpy as np
from scipy.optimize import root
from scipy.spatial.transform import Rotation

from benchmarks.common import median_seconds, print_table
from robot.default import default_robot
from robot.errors import UnreachableError
from robot.fk import forward_kinematics
from robot.guide import solve_guide_pose
from robot.kinematics import home_pose, inverse_kinematics
from robot.learned_seed import seed_network, workspace_samples
from robot.transforms import pose_to_matrix


def scipy_root_fk(robot, q: np.ndarray) -> tuple[np.ndarray, int]:
    """The generic peer: scipy.optimize.root (hybr) on the six leg equations, one pose."""
    p = robot.params
    T_base_home = home_pose(p)
    lengths = q + p.leg_length_at_zero

    def residual(x: np.ndarray) -> np.ndarray:
        R = Rotation.from_euler("ZYX", x[3:]).as_matrix()
        R_base = T_base_home[:3, :3] @ R
        t_base = T_base_home[:3, :3] @ x[:3] + T_base_home[:3, 3]
        return (
            np.linalg.norm(p.platform_joints @ R_base.T + t_base - p.base_joints, axis=1) - lengths
        )

    sol = root(residual, np.zeros(6), method="hybr", tol=1e-12)
    return sol.x, int(sol.nfev)


def _throughputs(robot, pose, q, T) -> dict[str, float]:
    """IK and FK poses per second, batched and one by one, beside scipy's root finder."""
    results: dict[str, float] = {}
    ik_batch = median_seconds(lambda: inverse_kinematics(robot, T))
    loop_n = 2000
    ik_loop = median_seconds(lambda: [inverse_kinematics(robot, T[k]) for k in range(loop_n)], 3)
    results["ik_poses_per_s"] = len(T) / ik_batch
    results["ik_loop_poses_per_s"] = loop_n / ik_loop

    fk_batch = median_seconds(lambda: forward_kinematics(robot, q, seed="learned"))
    peer_n = 200
    peer = median_seconds(lambda: [scipy_root_fk(robot, q[k]) for k in range(peer_n)], 3)
    results["fk_poses_per_s"] = len(q) / fk_batch
    results["fk_peer_poses_per_s"] = peer_n / peer
    x, _ = scipy_root_fk(robot, q[0])
    assert np.allclose(x, pose[0], atol=1e-6), "the peer must solve the same problem"
    return results


def _iterations(robot, pose, q) -> dict[str, float]:
    """FK's median Newton iterations from each seed."""
    nearby = pose_to_matrix(pose - np.array([0.5, -0.5, 0.5, 0.005, -0.005, 0.005]))
    return {
        f"fk_median_iterations_{name}": float(
            np.median(forward_kinematics(robot, q, seed=seed, fallback=False).iterations)
        )
        for name, seed in (("home", "home"), ("previous", nearby), ("learned", "learned"))
    }


def _latencies(robot, q, rng) -> dict[str, float]:
    """One FK pose's latency (us) and one guide-tube solve's (ms), medians."""
    single = []
    for k in range(300):  # warm-up
        forward_kinematics(robot, q[k], seed="learned")
    for k in range(2000):
        t0 = time.perf_counter()
        forward_kinematics(robot, q[k], seed="learned")
        single.append(time.perf_counter() - t0)

    tip = home_pose(robot.params)[:3, 3] + robot.guide.tip_platform
    solve_times = []
    for _ in range(40):
        d = np.array([*rng.uniform(-0.2, 0.2, 2), 1.0])
        entry = tip + np.array([*rng.uniform(-8, 8, 2), rng.uniform(10, 25)])
        t0 = time.perf_counter()
        with contextlib.suppress(UnreachableError):  # unreachable draws are timed too
            solve_guide_pose(robot, entry, d, 15.0)
        solve_times.append(time.perf_counter() - t0)
    return {
        "fk_single_us": float(np.median(single) * 1e6),
        "guide_solve_ms": float(np.median(solve_times) * 1e3),
    }


def _table(results: dict[str, float]) -> None:
    it = [results[f"fk_median_iterations_{n}"] for n in ("home", "previous", "learned")]
    print_table(
        "Robot kinematics (issue 2)",
        [
            (
                "IK throughput, vectorised (poses/s)",
                f"{results['ik_poses_per_s']:.3g}",
                f"loop {results['ik_loop_poses_per_s']:.3g} "
                f"(x{results['ik_poses_per_s'] / results['ik_loop_poses_per_s']:.0f})",
                ">= 1e6",
            ),
            (
                "FK throughput, batched (poses/s)",
                f"{results['fk_poses_per_s']:.3g}",
                f"scipy root {results['fk_peer_poses_per_s']:.3g} "
                f"(x{results['fk_poses_per_s'] / results['fk_peer_poses_per_s']:.0f})",
                ">= 2e5, >= 100x",
            ),
            (
                "FK median iterations: home / previous / learned",
                f"{it[0]:.0f} / {it[1]:.0f} / {it[2]:.0f}",
                "",
                "learned <= 4",
            ),
            ("FK single-pose latency (us, median)", f"{results['fk_single_us']:.0f}", "", "<= 50"),
            (
                "Guide-tube solve latency (ms, median)",
                f"{results['guide_solve_ms']:.1f}",
                "",
                "<= 20",
            ),
        ],
    )


def run() -> dict[str, float]:
    robot = default_robot()
    seed_network(robot)  # train or load once, outside the timings
    rng = np.random.default_rng(2026)
    pose, q = workspace_samples(robot, 20000, rng)
    T = pose_to_matrix(pose)
    results = _throughputs(robot, pose, q, T)
    results.update(_iterations(robot, pose, q))
    results.update(_latencies(robot, q, rng))
    _table(results)
    return results


if __name__ == "__main__":
    run()
