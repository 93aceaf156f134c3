"""cagegs_ns: cage-based deformation of trained splatfacto (3DGS) models.

Importing this package (and its maths modules) never imports nerfstudio; only
`cagegs_ns.ns` (nerfstudio glue) and the CLIs do, lazily.
"""

__version__ = "0.1.0"

from cagegs_ns.types import Cage, Splats

__all__ = ["Cage", "Splats", "__version__"]
