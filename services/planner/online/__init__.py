"""Online trajectory update (Sec. 4.5): the QP (4.68) on the linearised collocation.

The nominal (x*, u*) is the current reference re-sampled at N + 1 equidistant nodes
(Sec. 4.5), so it is taken as consistent (its own collocation residual is not fed
back: with zero perturbation the QP returns exactly zero deviation).

Modules:

- ``config``: ``OnlineConfig`` (the knobs of Sec. 4.5) and ``QPWeights`` (Q of (4.68a));
- ``linearise``: torque (4.68f), pixel (4.34)-(4.36) and hand-pose linearisations;
- ``kkt``: ``EqualityKKT``, the exact optimum under the equalities (4.68b,c) alone;
- ``pattern``: the sparsity pattern of the QP matrices, collected once;
- ``qp``: ``SegmentQP``, the QP (4.68) of one segment shape, updated in place per cycle;
- ``snapshot``: ``Snapshot``, the updater's reference at one revision (a rollback), and
  ``pose_change``;
- ``regrasp``: the plan's grasp angle phi_g, the motion of its hand poses for a new pose
  and phi_g, and the re-selection of phi_g when the moved grasp pose is out of reach;
- ``updater``: ``OnlineUpdater``, the schedule of Sec. 4.5 (segment 1 in a loop,
  segments 2 and 3 once) and its ``UpdateOutcome``;
- ``verify``: ``verify_segments``, the re-check of an update's limits.
"""

from services.planner.online.config import OnlineConfig, QPWeights
from services.planner.online.kkt import EqualityKKT
from services.planner.online.qp import QPResult, SegmentQP
from services.planner.online.updater import OnlineUpdater, UpdateOutcome
from services.planner.online.verify import verify_segments

__all__ = [
    "EqualityKKT", "OnlineConfig", "OnlineUpdater", "QPResult", "QPWeights",
    "SegmentQP", "UpdateOutcome", "verify_segments",
]
