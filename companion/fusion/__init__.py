"""Laser-corrected depth scale: the camera's depth is fixed against the LIDAR-Lite.

A pure core (time is passed in). Stereo depth from a ZED is often off by a near-constant factor (the
study measured 19.8 %); a laser rangefinder is a physical reference on board. The camera model here is

    Z_measured = scale * Z_true + offset_m        (per pixel, Z along the optical axis)

and the corrected depth is ``(Z_measured - offset_m) / scale``.

Downward laser (``rangefinder.orientation = 'down'``, the study's mounting). The laser range, the
vehicle attitude and the laser's position give a level ground plane through the laser's spot;
through the camera mount this becomes a plane ``n . X = d`` in the camera frame, so each pixel whose
ray points at the ground has a predicted depth ``Z_pred = d / (n . ray)``. Pixels that really see
the ground have ``Z_measured ~ scale * Z_pred + offset``; obstacles on the floor and walls are always
*closer* than the ground behind them, holes are NaN. The estimator finds the dominant mode of
``Z_measured / Z_pred`` (a histogram in log space), then fits the scale by iteratively reweighted
least squares with Tukey weights around it, on the pixels within the same ratio window around that
mode: the fit is then the same whatever scale error it corrects.

Slopes and attitude errors: a pure scale error leaves the *normal* of the camera's measured ground
unchanged, so the normal is re-fitted from the inlier pixels (in inverse depth, where a plane is
linear and stereo noise is homoscedastic) and the plane made to pass through the laser's spot
again; the scale is refitted against it, repeated until the normal settles. A turn under
``MIN_TILT_UPDATE_DEG`` from level is not taken (a few cm of depth offset mimics half a degree).
Finally scale and offset are fitted together (the offset only when the ground spans enough depth,
bounded by ``MAX_OFFSET_M``). The final plane gives ``ground_mask``: pixels whose corrected depth
lies on it, for the obstacle stage to ignore.

Forward laser (``'forward'``). The beam's hit point, from the laser's position and its range, projects
to one pixel through the camera mount; the median camera depth in a small window there over the
beam's true Z is a direct scale ratio (no offset).

Raw estimates are combined by a Kalman filter on (scale, offset) jointly, in information form. Each
fit contributes its information matrix (from the Tukey weights and the Z^2 noise model), which is
singular along scale-versus-offset when the ground spans little depth: such a frame then moves only
the depth predicted where the ground is, and the offset stays where the prior (scale 1 +- 0.35,
offset 0 +- 0.1 m) and earlier frames put it -- two scalar filters let scale and offset run off
together there. A fit's pixels are not independent and one frame's errors are correlated over the
whole ground, so its information is divided by an inflation learned from the frames' own scatter
(the innovation at the ground's weighted centre), and no frame counts for more than knowing the depth
there to FRAME_FLOOR (1 %). The first fit is combined with the prior at a quarter of its weight (fast
acquisition, low trust); a random-walk process noise is sized so that at nominal noise the filter is
a first-order lag of ``fusion.smoothing_s``. The confidence comes from the scale's variance. A fit
that jumps away from a confident estimate at the ground's centre by more than ``GATE`` (or four
standard deviations, whichever is larger) is refused as a disagreement.

Health states (``FusionResult.state``; ``reason`` says why in words):
- ``fused``    the laser is fresh and valid and the scale was (re)estimated on this frame;
- ``holding``  the laser is missing, stale, out of range, or the ground is not in view (or what the
               laser's plane calls ground behaves like a wall's base, close to a wall; or under
               MIN_GROUND_MEASURED of it has depth, in the dark): the last good
               estimate is applied while it is younger than ``fusion.hold_s``, confidence decaying;
- ``disagree`` the laser and the camera disagree wildly (scale beyond ``fusion.max_scale_error`` or a
               jump past the gate): the held estimate is used while young, else nothing;
- ``unfused``  no usable estimate (never had one, hold expired, fusion disabled), or the ground
               scatters from frame to frame by more than MAX_FRAME_SCATTER (in the dark it is
               mismatches, and reads short): depth passes through unchanged with scale 1.

While the estimate has not yet been confident (CONFIDENT over CONFIRM_FITS fits) it is applied only
where it brings depth nearer, min(measured, corrected), and the reason starts "acquiring".

Coordinates follow companion/frame.py: camera x right, y down, z forward; body FRD; mount yaw, pitch,
roll applied in that order; vehicle attitude aerospace roll/pitch (yaw is irrelevant to a level plane).

The package: ``ground`` (the ground plane and one frame's fit against it, or the forward beam's), ``robust``
(the fit's numeric kernels), ``scale`` (the scale filter) and ``state`` (``ScaleFusion``: the health
states over both, and the corrected depth). Import the public names from here.
"""

from __future__ import annotations

from ..frame import body_from_camera, level_from_body
from .ground import ground_plane_camera, laser_hit_camera, near_field_m, predicted_ground_depth
from .state import STATES, FusionResult, ScaleFusion, correct_depth

__all__ = ["ScaleFusion", "FusionResult", "STATES", "correct_depth", "body_from_camera", "level_from_body",
           "ground_plane_camera", "predicted_ground_depth", "laser_hit_camera", "near_field_m"]
