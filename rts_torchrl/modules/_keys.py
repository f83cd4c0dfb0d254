"""The ``_AcceptedKeys`` / ``set_keys`` pattern shared by RtS modules."""

from __future__ import annotations

from tensordict.nn import TensorDictModuleBase

from rts_torchrl.keys import rename_keys


class KeyedModule(TensorDictModuleBase):
    """Base for RtS modules: declares keys in a nested ``_AcceptedKeys`` dataclass.

    Subclasses list the keys they read in ``_in`` and those they write in ``_out`` (names of
    ``_AcceptedKeys`` fields); ``in_keys`` / ``out_keys`` follow renames made with
    :meth:`set_keys`.
    """

    _in: tuple[str, ...] = ()
    _out: tuple[str, ...] = ()

    def __init__(self) -> None:
        super().__init__()
        self._tensor_keys = self._AcceptedKeys()
        self._refresh_keys()

    def _refresh_keys(self) -> None:
        self.in_keys = [getattr(self._tensor_keys, n) for n in self._in]
        self.out_keys = [getattr(self._tensor_keys, n) for n in self._out]

    @property
    def tensor_keys(self):
        return self._tensor_keys

    def set_keys(self, **kwargs) -> KeyedModule:
        """Renames tensordict keys, e.g. ``set_keys(key=("my", "key"))``.

        Raises:
            ValueError: for a name that is not a key of this module.
        """
        rename_keys(self, kwargs)
        self._refresh_keys()
        return self

