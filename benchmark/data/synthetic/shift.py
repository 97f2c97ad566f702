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
rooms (clutter apart) from the same seeds. They also share the camera paths unless they differ in
a factor of :data:`PATH_FACTORS`: ``viewpoint`` moves the camera, and ``clutter`` changes the
free floor that the path is planned on.

**The default** (``synthetic.shift``'s defaults) is 0.5 of every factor's full strength
(materials 0.5 × 0.3; "full" is materials 0.3, every other factor 1), frozen by ``scenecl
calibrate`` on the dev scenes (``synthetic.seed: 0``) from properties of the data and of the
pre-trained network only, never from a method's outcome: the candidate strengths 0.35, 0.5, 0.65
and 0.8, with the benchmark preset's realism factors (pose error, label-filt holes), each run
without adaptation, and the rule fixed before the runs, the domain gap nearest real ScanNet's
9.2 points (the paper: 60.7 on the source test split, 51.5 on the adaptation scenes). 0.5 gave
8.3 (0.35: 10.2; 0.65: 13.5; 0.8: 14.1), within the dev scenes' wide interval of each other.
What was tried and why is in ``results/calibration/``. An earlier default (0.65) had been chosen
because it alone reached GT-Pse ≥ 90, with the pseudo-labels' gain among its targets: an outcome
under study, which a calibration must not use.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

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


FACTORS = tuple(f.name for f in fields(Shift))
FULL = {f: (0.3 if f == "materials" else 1.0) for f in FACTORS}  # each factor's full strength
DEFAULT_LEVEL = 0.5  # the frozen default: this share of every factor's full strength
PATH_FACTORS = frozenset({"viewpoint", "clutter"})  # the factors that change the camera paths
