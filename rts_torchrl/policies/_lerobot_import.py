"""Lazy, guarded imports of LeRobot (the optional ``lerobot`` extra).

LeRobot 0.4.4 declares ``torch<2.11`` and ``torchvision<0.26``; this project pins
``torch==2.13.0``, with which no torchvision wheel on PyPI imports. LeRobot's policy code
(pi0 / pi0.5 / SmolVLA flow heads, Diffusion Policy's diffusers schedulers) is plain
PyTorch, but its package imports torchvision at import time on every policy's path
(``lerobot.configs.policies`` -> ``lerobot.datasets.utils`` -> ``from torchvision import
transforms``; ``lerobot.configs.train`` -> ``lerobot.datasets.transforms`` ->
``torchvision.transforms.v2.Transform``; ``modeling_diffusion`` -> ``import torchvision``).
Only the dataset image augmentations and Diffusion Policy's ResNet image encoder *use* it.

:func:`import_lerobot` therefore imports LeRobot modules normally when torchvision
imports, and otherwise under :func:`torchvision_placeholder`, which serves an inert
``torchvision`` package for the duration of the import only. Every use of the placeholder
(calling anything, instantiating any class) raises :class:`ImportError` naming the
reason, so a path that really needs torchvision (an image-conditioned Diffusion Policy,
LeRobot datasets) fails loudly at the point of use, never silently.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import logging
import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = [
    "LEROBOT_INSTALL",
    "import_lerobot",
    "lerobot_available",
    "torchvision_importable",
    "torchvision_placeholder",
]

_logger = logging.getLogger(__name__)

#: the install command of the ``lerobot`` extra that keeps ``torch==2.13.0``
LEROBOT_INSTALL = (
    "pip install -c constraints.txt --no-deps lerobot==0.4.4 datasets==4.8.5 && "
    "pip install -c constraints.txt 'transformers>=4.57.1,<5' 'diffusers>=0.27.2,<0.36' "
    "'huggingface-hub>=0.34.2,<0.36' draccus==0.10.0 'einops>=0.8,<0.9' "
    "'accelerate>=1.10,<2' 'pyarrow>=21' 'dill>=0.3,<0.4.2' 'multiprocess<0.70.20' "
    "xxhash 'httpx<1' 'pyserial>=3.5,<4' 'deepdiff>=7.0.1,<9' 'av>=15,<16'"
)

_TORCHVISION_STATE: dict[str, object] = {}
_PLACEHOLDER_ACTIVE: list[bool] = []  # non-empty while torchvision_placeholder() runs


def lerobot_available() -> bool:
    """Whether the ``lerobot`` package is installed (without importing it)."""
    return importlib.util.find_spec("lerobot") is not None


def torchvision_importable() -> bool:
    """Whether the real torchvision imports here (tried once; a failed import is cleaned up).

    Examples:
        >>> isinstance(torchvision_importable(), bool)
        True
    """
    if "ok" not in _TORCHVISION_STATE:
        if importlib.util.find_spec("torchvision") is None:
            _TORCHVISION_STATE.update(ok=False, reason="torchvision is not installed")
        else:
            try:
                importlib.import_module("torchvision")
                _TORCHVISION_STATE.update(ok=True, reason="")
            except Exception as err:  # a wheel built for another torch raises RuntimeError
                for name in [n for n in sys.modules if n == "torchvision" or n.startswith("torchvision.")]:
                    del sys.modules[name]
                _TORCHVISION_STATE.update(ok=False, reason=f"torchvision does not import ({err!r})")
    return bool(_TORCHVISION_STATE["ok"])


def _missing(qualname: str) -> ImportError:
    reason = _TORCHVISION_STATE.get("reason") or "torchvision is unavailable"
    return ImportError(
        f"{qualname} needs torchvision, but {reason}; LeRobot was imported with an inert "
        "torchvision placeholder (rts_torchrl.policies.torchvision_placeholder). Use a "
        "LeRobot path that does not need it (e.g. a state-only Diffusion Policy), or an "
        "environment where torchvision imports beside torch."
    )


class _PlaceholderBase:
    """Base of placeholder classes: subclassable at import time, never instantiable."""

    def __new__(cls, *args, **kwargs):
        raise _missing(f"{cls.__module__}.{cls.__qualname__}")


class _PlaceholderModule(types.ModuleType):
    """An inert ``torchvision[.sub]`` module: attributes resolve, any use raises ImportError."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.__path__ = []  # a package, so ``import torchvision.x.y`` resolves through the finder
        self.__placeholder__ = True

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        full = f"{self.__name__}.{name}"
        if name[:1].isupper():  # a class: subclassable (``class T(v2.Transform)``), never built
            value = type(name, (_PlaceholderBase,), {"__module__": self.__name__, "__qualname__": name})
        else:  # a function or a submodule
            existing = sys.modules.get(full)
            value = existing if isinstance(existing, _PlaceholderModule) else _PlaceholderModule(full)
            if _PLACEHOLDER_ACTIVE:  # importable as a submodule only inside the block
                sys.modules[full] = value
        setattr(self, name, value)
        return value

    def __call__(self, *args, **kwargs):
        raise _missing(self.__name__)

    def __repr__(self) -> str:
        return f"<torchvision placeholder {self.__name__!r}>"


class _PlaceholderFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        if fullname == "torchvision" or fullname.startswith("torchvision."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        return _PlaceholderModule(spec.name)

    def exec_module(self, module):
        parent, _, child = module.__name__.rpartition(".")
        if parent and parent in sys.modules:
            setattr(sys.modules[parent], child, module)


@contextmanager
def torchvision_placeholder() -> Iterator[bool]:
    """Serves an inert ``torchvision`` while the block runs, if the real one does not import.

    Yields ``True`` when the placeholder is active. On exit the placeholder modules are
    removed from ``sys.modules`` again (modules imported inside the block keep their
    references), so code outside the block sees torchvision exactly as before.

    Examples:
        >>> with torchvision_placeholder() as active:
        ...     import torchvision
        >>> active == (not torchvision_importable())
        True
    """
    if torchvision_importable():
        yield False
        return
    finder = _PlaceholderFinder()
    sys.meta_path.insert(0, finder)
    _PLACEHOLDER_ACTIVE.append(True)
    try:
        yield True
    finally:
        _PLACEHOLDER_ACTIVE.pop()
        sys.meta_path.remove(finder)
        for name in [n for n, m in sys.modules.items() if isinstance(m, _PlaceholderModule)]:
            del sys.modules[name]


def import_lerobot(module: str = "lerobot") -> types.ModuleType:
    """Imports a LeRobot module, with a message naming the install command when it is missing.

    Args:
        module (str, optional): dotted module name, e.g.
            ``"lerobot.policies.diffusion.modeling_diffusion"``. Defaults to ``"lerobot"``.

    Raises:
        ImportError: LeRobot or one of the packages the module imports is not installed;
            the message names :data:`LEROBOT_INSTALL`.
    """
    if module in sys.modules:
        return sys.modules[module]
    if not lerobot_available():
        raise ImportError(
            f"{module} is not importable: the optional `lerobot` extra is not installed. "
            f"Install it without touching torch: {LEROBOT_INSTALL}"
        )
    root = logging.getLogger()
    root_handlers = list(root.handlers)
    with torchvision_placeholder() as active:
        if active:
            _logger.info("Importing %s with a torchvision placeholder (%s).", module,
                         _TORCHVISION_STATE.get("reason"))
        try:
            return importlib.import_module(module)
        except ModuleNotFoundError as err:
            raise ImportError(
                f"{module} imports {err.name!r}, which is not installed. The `lerobot` "
                f"extra's packages are: {LEROBOT_INSTALL}"
            ) from err
        finally:
            # lerobot.utils.import_utils calls logging.debug at import, which installs a root
            # stderr handler (logging.basicConfig) in a program that configured none
            for handler in [h for h in root.handlers if h not in root_handlers]:
                root.removeHandler(handler)
