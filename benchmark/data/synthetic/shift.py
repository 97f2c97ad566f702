r"""The domain shift between the pre-training rooms and the adaptation scenes, by named factor.

Each factor is a strength in [0, 1] (``synthetic.shift.<factor>``); 0 renders the adaptation
scenes as the pre-training rooms are rendered. Every factor acts on the rendered images only:
labels and geometry stay exact, and no noise is ever added to a prediction or a label, so every
error the network makes comes from the network looking at an image.

Two kinds of factors, by what the 3D map can do about the errors they cause:

*View-consistent* — every view of a surface looks alike, so the network errs alike in every view
and fusing views cannot fix it:

- ``materials``: the share of materials drawn from the target-style variants of their family
  (:mod:`.styles`: a navy sofa turns mustard or leather, oak turns walnut);
- ``illumination``: the room's light interpolated towards warm, dim evening light;
- ``clutter``: up to :data:`CLUTTER_ITEMS` extra boxes, chairs and plants on the floor, that
  occlude the furniture (:func:`.rooms.add_clutter`).

*View-dependent* — the same surface looks different from frame to frame, so the errors differ
between views and a majority over views can correct them:

- ``view_dependent``: glossy finishes (floors, wood, countertops, metal, screens) with
  highlights of the ceiling light and windows that move with the camera (:data:`GLOSS`);
- ``sensor``: more motion blur and noise, auto exposure that lags and drifts, white balance that
  drifts and corrects less of the light's colour (:mod:`.sensor`);
- ``viewpoint``: close-ups (the path passes nearer to furniture), partial views from wider yaw
  sweeps, and camera heights of 0.6–1.95 m with steeper pitch (:mod:`.camera`).

The strengths do not change which random numbers are drawn, so two settings render the same
rooms along the same paths and differ only by the factors (paired comparisons in the sweep).

**The default** (``synthetic.shift``'s defaults) is 0.65 of every factor's full strength
(materials 0.65 × 0.3; "full" is materials 0.3, every other factor 1). It was chosen against
what the paper reports on real ScanNet, never against an adaptation result: a domain gap of at
least 8 points (source test split vs the adaptation scenes' test frames, pre-trained network;
paper 60.7 → 51.5), GT-Pse of at least 90 % on the test frames (paper 93 %), pseudo-labels
better than the predictions on the test frames with a 95 % CI above 0 (paper +3.4), and a source
test split of 55–70 %. Measured with the default pre-trained network (source test 66.6 %),
1-Pred test accuracy / gap / GT-Pse test / 1-Pse − 1-Pred on the test frames (mean over the five
scenes, bootstrap CI), ``adapt.strategies=[]`` runs of the reference jobs:

=========================================  ======  =====  ======  ======================
setting                                    1-Pred   gap   GT-Pse  1-Pse − 1-Pred
=========================================  ======  =====  ======  ======================
every factor at 0.35 of full               56.4    10.2   88.7    +3.9 [+2.0, +5.8]
every factor at 0.5 of full                56.7     9.9   87.5    +3.9
**every factor at 0.65 of full (default)** 53.1    13.4   92.0    +5.9 [+1.6, +9.9]
every factor at full strength *            32.4    34.2
=========================================  ======  =====  ======  ======================

\* measured before a fix of the return walk, whose test frames then looked elsewhere. Only the
default reaches GT-Pse ≥ 90 % (its close-ups and low cameras see more of what the
adaptation frames mapped); weaker settings leave the gap near the paper's but GT-Pse below 90.
"""

from __future__ import annotations

from dataclasses import dataclass

CLUTTER_ITEMS = 6  # extra floor objects at clutter = 1

# specular coefficient added at view_dependent = 1 (highlights only show from about 0.1 up)
GLOSS = {
    "floor": 0.45, "wood": 0.35, "countertop": 0.4, "metal": 0.3, "plastic": 0.3,
    "ceramic": 0.3, "screen": 0.4, "whiteboard": 0.3, "cabinet_paint": 0.3, "door": 0.25,
    "frame": 0.2, "wall": 0.1, "sofa_fabric": 0.1, "upholstery": 0.1, "book": 0.1,
}
BROAD_SHININESS = 60.0  # sharper finishes (screens) widen towards this: visible reflections


@dataclass(frozen=True)
class Shift:
    """Factor strengths of one sequence (all 0 for the pre-training rooms)."""

    materials: float = 0.0
    illumination: float = 0.0
    view_dependent: float = 0.0
    sensor: float = 0.0
    viewpoint: float = 0.0
    clutter: float = 0.0

    def describe(self) -> str:
        on = [f"{k}={v:g}" for k, v in self.__dict__.items() if v]
        return ", ".join(on) or "none"
