"""The cut of one stage is consistent with the deformation it causes (model §4 step 2).

A quasi-static insertion at a constant δ into tissue of uniform properties cuts about the same material
length every stage. An explicit cut, computed from the field *before* the stage's load increment (model §4 step 2 as
written), makes a cut that stretches the shaft by g per unit cut make the next one δ − g·(this one): the cuts alternate
with ratio −g, and with g ≥ 1 they diverge until a cut is floored at zero (the needle "stalls" on every
other stage). Measured (issue 14, estimator helper): g ≈ 0.1–0.2 on the default scene and the stiffer
suite scenes, 0.4–0.6 on suite-soft-edge at its nominal tissue and > 1 one standard deviation softer
(E −1σ, F_c +1σ), where the straight insertion below cuts 2.66, 0.00, 3.25, 0.36 mm on stages 25–28.
The estimator's reduced state (model §4) cannot carry that mode, so its error there was the step's,
not the linearisation's. The step now cuts implicitly (`Simulator::implicit_cut_factor` in the core: one
secant step through the probed increment).

The claim tested: after the entry transient, no stage of a straight constant insertion cuts less than a
quarter of δ, and successive cuts differ by less than half of δ. An implicit cut (the length whose own
load increment leaves the shaft's world length equal to the inserted length) satisfies both for any g
(its cut is (δ + slack)/(1 + g), constant along a uniform insertion); the explicit one fails them
for g ≳ 0.6 (planted: with the secant's factor forced to 1 the soft-edge case below fails).
"""

from __future__ import annotations

import numpy as np
import pytest

from needle_py.tissue.scene import Scene
from needle_py.tissue.simulator import Simulator

#: Stages of the straight insertion, its insertion per stage (mm) and the entry transient (stages)
#: after which the cut should have settled.
STAGES, DELTA, TRANSIENT = 28, 2.8, 4


def _advances(name: str, softer: bool) -> np.ndarray:
    """Material advance of the tip per stage, mm, of a straight insertion at DELTA in scene ``name``
    (nominal tissue, or E −1σ and F_c +1σ of the scene's uncertainty)."""
    scene = Scene.builtin(name)
    sim = Simulator(scene)
    s = sim.parameters().copy()
    if softer:
        u = scene.uncertainty
        s[0] *= np.exp(-u.log_sigma_youngs_modulus)
        s[3] *= np.exp(u.log_sigma_cutting_force)
    controls = np.tile([DELTA, 0.0], (STAGES, 1))
    xs = np.array([sim.reduced(y) for y in sim.rollout(sim.initial_state(), controls, s)])
    return np.linalg.norm(np.diff(xs[:, :2], axis=0), axis=1)


def _check_settled(adv: np.ndarray) -> None:
    settled = adv[TRANSIENT:]
    assert settled.min() > 0.25 * DELTA, f"a stage cut {settled.min():.2f} mm of {DELTA} mm inserted"
    jump = np.abs(np.diff(settled)).max()
    assert jump < 0.5 * DELTA, f"successive cuts differ by {jump:.2f} mm (period-2 alternation)"


@pytest.mark.parametrize("softer", [False, True])
def test_default_scene_cuts_settle(softer: bool) -> None:
    _check_settled(_advances("default", softer))


def test_soft_edge_cuts_settle_one_sigma_softer() -> None:
    _check_settled(_advances("suite-soft-edge", softer=True))
