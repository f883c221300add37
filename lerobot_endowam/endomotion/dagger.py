"""On-policy data for DAgger: a trained policy drives the recording, the labelling rule labels it.

Behaviour cloning only sees the states the expert visits; a policy that drifts (toward a wall, past
a target) meets states it never saw labelled. DAgger (Ross et al., 2011) rolls the policy out,
labels the frames it visited with the teacher, aggregates them with the data so far and retrains.
Here the teacher is the same camera-side annotator + labelling rule that labels the expert's
recordings (episodes.py), so aggregated data has one labelling; the privileged expert only takes
over a step with probability beta (rollouts.record), which keeps episodes going long enough to
visit the later phases.

`endowam-build-dataset --driver-policy CKPT --driver-beta B --base-dataset ROOT` builds it: the
policy's rollouts (kept whatever their outcome: a failure is what DAgger learns from), annotated
and roll-augmented like the expert's, merged after the base dataset into one new dataset.

The builder never loads a policy itself (the policies import this package's schema): the command
that runs the build loads and checks the driver and hands the builder a `DriverSpec`, a factory of
`rollouts.Driver`s and what the data depends on (the driver's weights and config options).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .rollouts import Driver


@dataclass(frozen=True)
class DriverSpec:
    """What drives a DAgger build's rollouts, loaded and checked by the command that runs the build.

    `make(task)` gives the driver of one procedure; a build's worker processes receive it, so it is
    picklable (a module-level function, or a functools.partial of one). `weights` is the digest of
    the driver's weights (not where they lie) and `options` its config options as its config holds
    them (one spelling per value): both are part of the build's plan. `per_task`: a driver serves
    one procedure only (made once per procedure), else one serves every procedure."""

    make: Callable[[str], Driver]
    weights: str
    options: tuple[str, ...] = ()
    per_task: bool = False

    def plan(self, beta: float) -> dict:
        """The plan's record of the driver: its weights, beta and (only when given) its options."""
        out = {"weights": self.weights, "beta": beta}
        if self.options:
            out["options"] = list(self.options)
        return out
