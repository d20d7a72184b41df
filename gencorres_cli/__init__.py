"""gencorres: dense, consistent correspondences across deformable shape collections
(GenCorres, ICLR 2024).

The Python API (``gencorres.api``, imported on first use so that the command line starts
fast): ``fit``, ``match``, ``evaluate``, ``evaluate_protocol``, ``implicit``, ``register``,
``refine``, ``check``, ``interpolate``, ``show``, ``open_run`` and the ``Run`` folder object.

Subpackages: ``gencorres.models`` (the generators, regularizers, meshing),
``gencorres.registration`` (ARAP ICP, guided fitting, ZoomOut, consensus),
``gencorres.eval`` (geodesic errors, the protocol), ``gencorres.geometry`` (mesh and
nearest-neighbour helpers).
"""

__version__ = "0.3.0"

_API = ("fit", "match", "evaluate", "evaluate_protocol", "implicit", "register", "refine",
        "check", "interpolate", "show", "open_run", "Run", "Interrupted")


def __getattr__(name):
    if name in _API:
        from gencorres import api

        return getattr(api, name)
    raise AttributeError(f"module 'gencorres' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_API))
