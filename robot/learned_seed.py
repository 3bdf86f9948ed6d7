"""The paper's learned FK initial guess: a small neural network from displacements to pose.

Paper sec. III-A: "BP neural network could be used firstly to obtain the non-exact forward
kinematic solution [...] then exact solution would be obtained with Newton-Raphson". The
network is a 6-32-32-6 tanh multilayer perceptron trained with scikit-learn on poses sampled
uniformly over the reachable workspace (within every limit), inputs the six displacements
scaled by the stroke, outputs the pose vector relative to home scaled to about unit range.

Trained weights ship with the package for the default robot (``robot/data``) and are cached
on disk for any other geometry (``$SPINE_NAV_CACHE``, default ``~/.cache/spine-nav``), so a
robot is trained once (a few seconds) and then loads in milliseconds. Inference is a
hand-written numpy forward pass over the stored weights: it is two matrix products, and
scikit-learn's ``predict`` spends ~100 us per call on input validation, twice the single-pose
FK budget.
"""

from __future__ import annotations

import hashlib
import os
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.threads import single_threaded_blas
from robot.model import StewartRobot
from robot.transforms import pose_to_matrix
from robot.workspace import workspace_samples

HIDDEN_LAYERS = (32, 32)
TRAINING_SAMPLES = 4000
TRAINING_SEED = 20261214
FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class FKSeedNetwork:
    """Trained weights of the learned FK seed.

    Attributes
    ----------
    weights : tuple of ndarray
        Layer weight matrices (in, out).
    biases : tuple of ndarray
        Layer biases.
    q_scale : float
        Input scaling: displacements (mm) are divided by it.
    pose_scale : (6,) ndarray
        Output scaling: network outputs are multiplied by it (mm, rad).
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    q_scale: float
    pose_scale: np.ndarray

    def predict_pose(self, q: np.ndarray) -> np.ndarray:
        """Approximate poses relative to home, (N, 6) mm and rad, from displacements (N, 6) mm."""
        h = np.asarray(q, dtype=float) / self.q_scale
        for W, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            h = np.tanh(h @ W + b)
        return (h @ self.weights[-1] + self.biases[-1]) * self.pose_scale

    def predict(self, q: np.ndarray) -> np.ndarray:
        """Approximate ``T_home_platform``, (N, 4, 4), from displacements (N, 6) mm."""
        return pose_to_matrix(self.predict_pose(q))


@single_threaded_blas
def train_seed_network(
    robot: StewartRobot, samples: int = TRAINING_SAMPLES, seed: int = TRAINING_SEED
) -> FKSeedNetwork:
    """Train the learned FK seed for a robot (scikit-learn MLP, L-BFGS), deterministic; on
    one BLAS thread (its matrices are 4000 x 32: two threads cost ~20x the CPU)."""
    from sklearn.neural_network import MLPRegressor

    rng = np.random.default_rng(seed)
    pose, q = workspace_samples(robot, samples, rng)
    q_scale = float(np.max(np.abs(robot.limits.stroke_mm)))
    pose_scale = np.abs(pose).max(axis=0)
    mlp = MLPRegressor(
        hidden_layer_sizes=HIDDEN_LAYERS,
        activation="tanh",
        solver="lbfgs",
        max_iter=300,
        tol=1e-10,
        random_state=seed % (2**31),
    )
    import warnings

    from sklearn.exceptions import ConvergenceWarning

    with warnings.catch_warnings():
        # L-BFGS stops at max_iter by design here: the seed only needs ~0.1 mm accuracy.
        warnings.simplefilter("ignore", ConvergenceWarning)
        mlp.fit(q / q_scale, pose / pose_scale)
    return FKSeedNetwork(
        weights=tuple(np.array(w) for w in mlp.coefs_),
        biases=tuple(np.array(b) for b in mlp.intercepts_),
        q_scale=q_scale,
        pose_scale=pose_scale,
    )


def robot_key(robot: StewartRobot) -> str:
    """A hash of everything the network depends on: parameters, stroke, orientation limit."""
    lim = robot.limits
    data = robot.params.key() + lim.stroke_mm.tobytes() + robot.actuator_scale.tobytes()
    data += np.array([lim.orientation_max, lim.base_cone, lim.platform_cone]).tobytes()
    data += f"v{FORMAT_VERSION}{HIDDEN_LAYERS}{TRAINING_SAMPLES}".encode()
    return hashlib.sha256(data).hexdigest()[:24]


def cache_dir() -> Path:
    """Where trained networks are kept: ``$SPINE_NAV_CACHE`` or ``~/.cache/spine-nav``."""
    return Path(os.environ.get("SPINE_NAV_CACHE", Path.home() / ".cache" / "spine-nav"))


def _save(network: FKSeedNetwork, path: Path) -> None:
    from common.files import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"w{k}": w for k, w in enumerate(network.weights)}
    arrays |= {f"b{k}": b for k, b in enumerate(network.biases)}
    atomic_write(
        path,
        lambda f: np.savez(f, q_scale=network.q_scale, pose_scale=network.pose_scale, **arrays),
        binary=True,
    )


def _load(path: Path) -> FKSeedNetwork:
    # The file opened here so that it is closed even when numpy cannot read it.
    with open(path, "rb") as f, np.load(f, allow_pickle=False) as data:
        n = len([k for k in data.files if k.startswith("w")])
        network = FKSeedNetwork(
            weights=tuple(data[f"w{k}"] for k in range(n)),
            biases=tuple(data[f"b{k}"] for k in range(n)),
            q_scale=float(data["q_scale"]),
            pose_scale=np.array(data["pose_scale"]),
        )
    if n == 0 or not all(np.all(np.isfinite(w)) for w in network.weights):
        raise ValueError("no finite weights")
    return network


PACKAGED = Path(__file__).parent / "data"


# Networks by content (``robot_key``): two equal robots share one, and no robot is kept alive.
_NETWORK_BY_KEY: dict[str, FKSeedNetwork] = {}
_NETWORKS_KEPT = 32


def _train_in_view(robot: StewartRobot) -> FKSeedNetwork:
    """:func:`train_seed_network`, said on a terminal (tens of seconds, once per robot: the
    first ``robot fk`` of a new robot would otherwise sit silent); nothing in a pipe."""
    import sys

    from tqdm import tqdm

    desc = f"training the FK seed network for this robot (once; kept in {cache_dir()})"
    with tqdm(
        total=1, desc=desc, file=sys.stderr, disable=None, bar_format="{desc}: {elapsed}"
    ) as bar:
        network = train_seed_network(robot)
        bar.update(1)
    return network


def _network_for(robot: StewartRobot) -> FKSeedNetwork:
    # Stored with the model for the shipped robot; cached per machine for any other.
    from common.cache import load_or_build

    key = robot_key(robot)
    network = _NETWORK_BY_KEY.get(key)
    if network is not None:
        return network
    shipped = PACKAGED / f"fk-seed-{key}.npz"
    if shipped.exists():
        network = _load(shipped)  # part of the package: a broken one is a broken install
    else:
        network = load_or_build(
            cache_dir() / f"fk-seed-{key}.npz",
            _load,
            lambda: _train_in_view(robot),
            lambda path, built: _save(built, path),
        )
    while len(_NETWORK_BY_KEY) >= _NETWORKS_KEPT:
        _NETWORK_BY_KEY.pop(next(iter(_NETWORK_BY_KEY)))
    _NETWORK_BY_KEY[key] = network
    return network


# Per-object cache in front of the content cache: hashing the parameters costs more than the
# single-pose FK budget allows.
_NETWORK_BY_OBJECT: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def seed_network(robot: StewartRobot) -> FKSeedNetwork:
    """The learned FK seed of a robot: from memory, from the disk cache, or trained now."""
    network = _NETWORK_BY_OBJECT.get(robot)
    if network is None:
        network = _NETWORK_BY_OBJECT[robot] = _network_for(robot)
    return network
