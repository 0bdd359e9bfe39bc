"""The functional API of the projectors: pure tensor kernels, re-exported from their homes.

``from lfdeconv.projector import functional as fn`` keeps working; each name lives in one module:

========================  ====================================================================
:mod:`~lfdeconv.projector.taps`        ``AxisTaps``, ``axis_taps``, ``grid_taps`` (docs/theory.md#the-polyphase-projector tap ranges)
:mod:`~lfdeconv.projector.weights`     ``polyphase_weight`` (the tap-major conv weight of ``H`` or ``Ht``)
:mod:`~lfdeconv.projector.plan`        ``TapPrefix``, ``DepthPlan``, ``depth_plan``, ``depth_tap_support``
:mod:`~lfdeconv.projector.correlate`   ``polyphase_correlate`` and its adjoint, ``space_to_depth``, ...
:mod:`~lfdeconv.projector.projection`  ``forward_project``, ``back_project``, ``back_project_shared``
:mod:`~lfdeconv.projector.autograd`    ``PolyphasePair``, ``forward_project_pair``, ``back_project_pair``
:mod:`~lfdeconv.projector.direct`      ``forward_project_direct``, ``back_project_direct`` (references)
========================  ====================================================================

The :class:`~lfdeconv.LightFieldProjector` module (:mod:`lfdeconv.projector.module`) wraps them.
"""
from lfdeconv.projector.autograd import (
    PolyphasePair,
    back_project_pair,
    backproject_adjoint_pair,
    forward_project_pair,
    project_adjoint_pair,
)
from lfdeconv.projector.correlate import (
    IM2COL_MAX_INNER,
    IM2COL_MAX_TAP_MACS,
    IM2COL_SCRATCH_ELEMENTS,
    STRATEGIES,
    choose_strategy,
    depth_to_space,
    polyphase_correlate,
    polyphase_correlate_adjoint,
    space_to_depth,
)
from lfdeconv.projector.direct import back_project_direct, forward_project_direct
from lfdeconv.projector.plan import DepthPlan, TapPrefix, depth_plan, depth_tap_support
from lfdeconv.projector.projection import back_project, back_project_shared, forward_project
from lfdeconv.projector.taps import AxisTaps, axis_taps, grid_taps
from lfdeconv.projector.weights import polyphase_weight

__all__ = [
    "AxisTaps",
    "DepthPlan",
    "IM2COL_MAX_INNER",
    "IM2COL_MAX_TAP_MACS",
    "IM2COL_SCRATCH_ELEMENTS",
    "PolyphasePair",
    "STRATEGIES",
    "TapPrefix",
    "axis_taps",
    "back_project",
    "back_project_direct",
    "back_project_pair",
    "back_project_shared",
    "backproject_adjoint_pair",
    "choose_strategy",
    "depth_plan",
    "depth_tap_support",
    "depth_to_space",
    "forward_project",
    "forward_project_direct",
    "forward_project_pair",
    "grid_taps",
    "polyphase_correlate",
    "polyphase_correlate_adjoint",
    "polyphase_weight",
    "project_adjoint_pair",
    "space_to_depth",
]
