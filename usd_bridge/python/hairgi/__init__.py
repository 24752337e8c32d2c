"""hairgi: point-based ambient occlusion and colour bleeding for hair.

``hairgi.bake(stage, out)`` runs the whole pipeline on an open ``Usd.Stage``;
``python -m hairgi`` (or the ``hairgi`` command) does the same from a file.
The numeric core is the Rust extension ``hairgi._core``.
"""

from ._core import __version__, core_version
from .errors import HairGIError, InputError, StrictError
from .run import BakeResult, bake

__all__ = ["bake", "BakeResult", "HairGIError", "InputError", "StrictError", "__version__", "core_version"]
