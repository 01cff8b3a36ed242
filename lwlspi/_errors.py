"""Exceptions of the lwlspi package (they subclass the builtins, like scikit-learn's)."""


class NotFittedError(ValueError, AttributeError):
    """Raised when a fitted attribute or method is used before ``fit``."""


class DimensionError(ValueError):
    """Raised when an array has the wrong number of dimensions or the wrong shape."""
