"""The identity baseline: each query gets its first reference's pose."""

from __future__ import annotations

from .base import Estimator, Outcome, QueryInputs


class IdentityEstimator(Estimator):
    name = "identity"
    uses_maps, uses_matches, needs = True, False, "nothing"  # given maps, it reads none
    reads = frozenset()

    def estimate(self, inputs: QueryInputs) -> Outcome:
        return inputs.reference_frames[0].cam_from_world.copy(), {"status": "ok"}
