"""``hairgi bake --preview PATH``: an image of the baked result from the scene camera.

The core draws it (``hairgi._core.render_preview``, ``src/preview.rs``); here the
path is checked before any work, frames are chosen, and the files are written
atomically once the run has succeeded.

- ``.png``: two panels side by side, ``1 - ao`` in grey and the indirect diffuse
  (one panel when the scene has no lights), 8-bit sRGB, on a dark slate background.
- ``.exr``: one panel, float channels ``ao``, ``indirect.R/G/B``, ``R/G/B`` (AO
  shading, premultiplied by ``A``), ``A`` (coverage), ``Z`` (depth), ``hair``
  (coverage by hair).
- A path with a run of ``#`` (``preview.####.png``) gets one image per frame, the
  frame number zero-padded to the run's length; otherwise one image of the first
  frame computed.
- The view is the scene camera's; without one, an orthographic view from the
  front (+Z with Y up, -Y with Z up), 30 degrees above, that frames the hair and
  the meshes to fill the panel (5 % margin).
- ``hair="curves"`` (default) draws every hair curve as a camera-facing ribbon
  of its width, shaded by the transfer stage's per-CV ``ao`` / ``indirect``
  interpolated along the curve with its basis: at least one pixel wide, a hair
  thinner than a pixel covering it in proportion, composited back to front over
  the meshes, so a groom reads as a soft mass (``src/preview/ribbons.rs``).
  Needs the transfer stage.
- ``hair="points"`` draws the baked hair points instead, as discs:
  ``discs="surfel"`` (default) draws each hair point as the disc the GI stage
  sees: radius ``sqrt(area / pi)``, facing the point's normal (an ellipse on
  screen), together with the disc of its width, so its diameter is
  ``max(width, 2 sqrt(area / pi))`` where it faces the camera; ``"width"`` draws
  only the disc of its projected width (at least one pixel), thin strands.
"""

from __future__ import annotations

import os
import re
import time as _time

from . import _core, usd_io
from .errors import InputError

FORMATS = {".png": "png", ".exr": "exr"}
DEFAULT_WIDTH = 960
DISCS = ("surfel", "width")
DEFAULT_DISCS = "surfel"
HAIR = ("curves", "points")
DEFAULT_HAIR = "curves"
_RUN = re.compile(r"#+")


def check_path(path, params, width, discs=DEFAULT_DISCS, hair=DEFAULT_HAIR):
    """The format ("png" / "exr"); raises InputError before any work for a bad path or a run that has no AO."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS:
        raise InputError(f"--preview {path}: the image must end in .png or .exr")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(f"--preview {path}: folder {folder} does not exist")
    if len(_RUN.findall(os.path.basename(path))) > 1:
        raise InputError(f"--preview {path}: at most one run of '#' (the frame number)")
    stages = (params or {}).get("stages", {})
    for stage in ("filter", "gi"):
        if stages.get(stage) is False:
            raise InputError(f"--preview {path}: shows the ao of the GI stage, which needs stages.{stage} (drop --no-{stage})")
    if not isinstance(width, int) or not 1 <= width <= 16384:
        raise InputError(f"--preview-width {width!r}: expected an integer in 1..16384")
    if discs not in DISCS:
        raise InputError(f"--preview-discs {discs!r}: expected one of {', '.join(DISCS)}")
    if hair not in HAIR:
        raise InputError(f"--preview-hair {hair!r}: expected one of {', '.join(HAIR)}")
    if hair == "curves" and stages.get("transfer") is False:
        raise InputError(f"--preview {path}: the curves are shaded by the per-CV ao of the transfer stage, which "
                         "needs stages.transfer (drop --no-transfer, or use --preview-hair points)")
    return FORMATS[ext]


def frame_path(path, time):
    """``path`` with its run of ``#`` replaced by the frame number (0 for the default time)."""
    name = os.path.basename(path)
    m = _RUN.search(name)
    if m is None:
        return path
    t = 0.0 if time is None else float(time)
    number = f"{int(t):0{len(m.group())}d}" if t == int(t) else f"{t:0{len(m.group()) + 2}.1f}"
    return os.path.join(os.path.dirname(path), name[: m.start()] + number + name[m.end():])


class Preview:
    """Renders the frames a ``--preview`` path asks for and writes them at the end."""

    def __init__(self, path, params, stage, resolution, width=DEFAULT_WIDTH, discs=DEFAULT_DISCS, hair=DEFAULT_HAIR):
        self.path = path
        self.format = check_path(path, params, width, discs, hair)
        self.discs = discs
        self.hair = hair
        self.per_frame = _RUN.search(os.path.basename(path)) is not None
        self.width = width
        up = stage.GetMetadata("upAxis") if stage is not None else "Y"
        self.up_axis = up if up in ("Y", "Z") else "Y"
        self.resolution = [int(resolution[0]), int(resolution[1])]
        self.images: list[tuple[str, bytes]] = []
        self.indirect_scale = None
        self.records: list[dict] = []

    def wants(self, i_frame):
        return self.per_frame or i_frame == 0

    def render(self, session, frame, result):
        """Renders one frame; returns the report's stage entry."""
        t0, cpu0 = _time.perf_counter(), _time.process_time()
        out = _core.render_preview(session, frame, result, self.format, self.width, self.up_axis,
                                   self.resolution, self.indirect_scale, self.discs, self.hair)
        # Every frame of a sequence uses the first frame's indirect exposure, so they compare.
        if self.indirect_scale is None and out["indirect_scale"] is not None:
            self.indirect_scale = float(out["indirect_scale"])
        path = os.path.abspath(frame_path(self.path, frame["time"]))
        self.images.append((path, bytes(out["bytes"])))
        self.records.append({"path": path, "time": frame["time"], "width": out["width"], "height": out["height"],
                             "camera": out["camera"], "indirect_scale": out["indirect_scale"], "discs": self.discs,
                             "hair": self.hair})
        return {"stage": "preview", "seconds": _time.perf_counter() - t0,
                "n_in": out["n_points"] + out["n_curves"] + out["n_triangles"], "n_out": out["covered"],
                "stats": {"hair": self.hair, "cpu_seconds": _time.process_time() - cpu0, "points": out["n_points"], "curves": out["n_curves"],
                          "ribbon_pieces": out["n_pieces"], "triangles": out["n_triangles"],
                          "covered_pixels": out["covered"], "hair_pixels": out["hair_pixels"], "discs": self.discs,
                          "width": out["width"], "height": out["height"],
                          "camera": out["camera"]}}

    def write_temps(self):
        """Writes every image to a new temporary file beside its path and
        returns the ``(temporary, final)`` pairs, for the bake to rename with
        its layer and report (``usd_io.commit_files``): an interrupt or an
        error before then leaves no image behind either."""
        pairs = []
        try:
            for path, data in self.images:
                tmp = usd_io.temp_path_beside(path)
                pairs.append((tmp, os.path.abspath(path)))
                with open(tmp, "wb") as f:
                    f.write(data)
        except BaseException:
            for tmp, _ in pairs:
                usd_io.remove_quietly(tmp)
            raise
        return pairs
