"""hairgi: point-based ambient occlusion and colour bleeding for hair.

``hairgi.bake(stage, out)`` runs the whole pipeline on an open ``Usd.Stage``;
``python -m hairgi`` (or the ``hairgi`` command) does the same from a file.
The numeric core is the Rust extension ``hairgi._core``.
"""

from . import schema as _schema

_schema.register()  # before any stage is opened: see hairgi.schema.register

from ._core import __version__, core_version  # noqa: E402
from .errors import HairGIError, InputError, Interrupted, StrictError  # noqa: E402
from .run import BakeResult, bake  # noqa: E402
from .stitch import StitchResult, stitch  # noqa: E402  (the function; the module stays hairgi.stitch in sys.modules)

__all__ = ["bake", "BakeResult", "stitch", "StitchResult", "HairGIError", "InputError", "Interrupted", "StrictError", "__version__", "core_version"]
