"""The loop's divergence guard: the step policy's rules (:mod:`hhcctl.pipelines.step_policy`).

The rules (first-step gain, trust region relaxed when a step met its prediction, revert
and damped step after a divergence, stop after a second one, never leave the rig worse
than the best point) live in the library, where ``hhcctl solve`` reaches them too; the
loop carries the decisions out through its ordinary push path. The names below are the
loop's historical ones.
"""

from __future__ import annotations

from hhcctl.pipelines.step_policy import (Decision, PolicySettings, PolicyState, StepPolicy,
                                          final_fallback, judge, load_norm, noise_allowance)

GuardSettings = PolicySettings
GuardState = PolicyState

__all__ = ["GuardSettings", "GuardState", "Decision", "StepPolicy", "judge", "load_norm",
           "noise_allowance", "final_fallback"]
