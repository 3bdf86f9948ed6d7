"""One named random stream per simulated error source.

A trial's seed used to feed one generator that every source drew from in turn, and some
sources were seeded with the same integer (the as-built robot and the laser tracker's session
both ``default_rng(seed)``): two error sources were then the same random numbers, and adding or
ablating one source shifted every later draw. Here each source has its own stream, spawned from
the trial's seed with numpy's ``SeedSequence.spawn`` (statistically independent children,
numpy's recommended way): switching one source off or drawing more from it leaves every other
source's draws as they were.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class ErrorStreams:
    """The generators of one trial, one per error source.

    Attributes
    ----------
    robot : the as-built robot's manufacturing and unmodeled errors.
    laser : the laser tracker's placement and its measurement noise (the calibration session).
    tracker : the optical tracker's systematic field and jitter model.
    room : where the optical tracker stands over the patient.
    registration : the fiducials' localisation in the CT and with the pointer.
    setup : the holding arm's set-up of the robot at each level.
    tools : the pointer's pivot and the tube calibration.
    tracking : each frame the optical tracker reports.
    drilling : the robot's joint play at the final pose (the tube the drill follows).
    camera_rig : the demo's stereo camera rig's calibration error.
    imaging : the phantom's CT (scanner noise) and the C-arm shots (their isocentres, quantum
        noise).
    """

    robot: np.random.Generator
    laser: np.random.Generator
    tracker: np.random.Generator
    room: np.random.Generator
    registration: np.random.Generator
    setup: np.random.Generator
    tools: np.random.Generator
    tracking: np.random.Generator
    drilling: np.random.Generator
    camera_rig: np.random.Generator
    imaging: np.random.Generator

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The sources, in the order their streams are spawned (fixed: adding a source goes
        at the end, so the others keep their streams)."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_seed(cls, seed: int) -> ErrorStreams:
        """Spawn one child of ``SeedSequence(seed)`` per source."""
        children = np.random.SeedSequence(seed).spawn(len(cls.names()))
        return cls(*(np.random.default_rng(c) for c in children))

    @classmethod
    def seed_of(cls, seed: int, name: str) -> int:
        """An integer seed of source ``name``'s stream, for the functions that take one
        (e.g. :func:`phantoms.as_built.make_as_built`)."""
        k = cls.names().index(name)
        child = np.random.SeedSequence(seed).spawn(len(cls.names()))[k]
        return int(child.generate_state(1, np.uint32)[0])
