"""Exceptions and warnings of the lwlspi package (they subclass the builtins, like scikit-learn's)."""


class NotFittedError(ValueError, AttributeError):
    """Raised when a fitted attribute or method is used before ``fit``."""


class DimensionError(ValueError):
    """Raised when an array has the wrong number of dimensions or the wrong shape."""


class DataValueError(ValueError):
    """Raised by ``fit`` for a value it cannot use: NaN, inf, or so large that the quadratic
    features (15) or their sums A_k would overflow float64. The message names the array, the
    first bad row and the fix."""


class DivergenceError(ArithmeticError):
    """Raised by ``fit`` (``on_divergence="raise"``, or when already the first iterate is not
    finite) when theta, A_k, b_k or the TD error stops being finite.

    Attributes: ``iteration`` (1-based), ``quantity`` ("A_k", "b_k", "theta" or "td_rms"),
    ``models`` (the indices k of the local models involved).
    """

    def __init__(self, message, iteration, quantity, models):
        super().__init__(message)
        self.iteration, self.quantity, self.models = iteration, quantity, list(models)


class DivergenceWarning(RuntimeWarning):
    """``fit`` stopped at a non-finite iterate and kept the last finite one (converged_ False);
    or ``policy`` met a non-finite blended model at some states."""


def caller_stacklevel() -> int:
    """The ``stacklevel`` for a ``warnings.warn`` in the calling function that names the first
    frame outside this package: the user's line, however deep in lwlspi the warning is made."""
    import sys

    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_globals.get("__name__", "").split(".")[0] == "lwlspi":
        frame, level = frame.f_back, level + 1
    return level
