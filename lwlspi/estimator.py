"""The constructor-argument conventions of scikit-learn, shared by LWLSPI and the baselines."""

from __future__ import annotations


class Params:
    """get_params / set_params / repr over the constructor arguments named in ``_PARAMS``.

    The constructor stores its arguments as attributes of the same names and validates them
    only at fit, so ``sklearn.base.clone`` and parameter searches work. ``_REPR_SKIP``: the
    arguments left out of the repr (large arrays).
    """

    _PARAMS: tuple[str, ...] = ()
    _REPR_SKIP: tuple[str, ...] = ()

    def get_params(self, deep: bool = True) -> dict:
        """The constructor arguments, as given (``deep`` as scikit-learn passes it: no argument
        is itself an estimator)."""
        return {name: getattr(self, name) for name in self._PARAMS}

    def set_params(self, **params):
        """Set constructor arguments by name; the values are checked by the next fit (or
        check_params). Returns self."""
        unknown = sorted(set(params) - set(self._PARAMS))
        if unknown:
            raise ValueError(f"{unknown[0]!r} is not a parameter of {type(self).__name__}; the "
                             f"parameters are {', '.join(self._PARAMS)}")
        for name, value in params.items():
            setattr(self, name, value)
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items() if k not in self._REPR_SKIP)
        return f"{type(self).__name__}({args})"
