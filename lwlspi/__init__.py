"""Locally Weighted Least Squares Policy Iteration (Howard & Nakamura, IROS 2013).

numpy + scipy only. See docs/lwlspi.md for the API and the choices where the paper is
ambiguous.
"""

__version__ = "0.1.0"

from ._errors import (  # noqa: E402
    DataValueError,
    DimensionError,
    DivergenceError,
    DivergenceWarning,
    NotFittedError,
)
from .features import local_derivatives, quadratic_features  # noqa: E402
from .improvement import box_minimise, clip_minimise  # noqa: E402
from .model import LWLSPI, DataWeightWarning  # noqa: E402
from .weights import allocate_centres  # noqa: E402

__all__ = [
    "LWLSPI",
    "NotFittedError",
    "DimensionError",
    "DataValueError",
    "DivergenceError",
    "DivergenceWarning",
    "DataWeightWarning",
    "quadratic_features",
    "local_derivatives",
    "box_minimise",
    "clip_minimise",
    "allocate_centres",
    "__version__",
]
