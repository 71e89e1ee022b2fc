"""What a module keeps between calls: :class:`Cache`, one per module, each value in a slot.

A module that derives something costly from its own tensors (rotated filters and their spectra,
pairwise terms and their message stages, the spectra of the parts' rectangles) owns one
:class:`Cache` and asks it for the value: the cache makes it once and hands back the kept value
while the tensors it came from are the same tensors, unchanged, and the rest of its key is the
same. Nothing is kept process-wide, so dropping a module drops what it kept, and
:func:`clear_caches` empties the caches of a module and of its submodules.

The policy, for every cache alike:

- a value is made afresh, and not kept, when making it would record an autograd graph
  (:func:`torchparse.gradmode.records_graph` of its tensors): a kept graph could not be
  differentiated twice;
- a value made inside ``torch.inference_mode`` is an inference tensor, which autograd may not
  save outside that mode: whether inference mode is on is part of every key, so a value made in
  one mode is never handed out in the other;
- a tensor that keeps no version counter (an inference tensor) cannot be watched for in-place
  changes: a value made from one is made afresh every time.

Keeping a value changes the time a call takes, never its numbers: a kept value is what the same
computation would give again.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from .gradmode import records_graph

__all__ = ["Cache", "clear_caches", "tensor_version"]


def tensor_version(t: Tensor) -> int | None:
    """How many times ``t``'s storage has been changed in place (``None`` for an inference tensor,
    which keeps no count).

    PyTorch offers no public read of this counter, only ``torch.autograd.graph.increment_version``
    to raise it; autograd itself checks saved tensors against it. This function is the one place
    that reads the private ``Tensor._version``, so that a change in PyTorch touches one line.

    Examples:
        >>> w = torch.zeros(3)
        >>> before = tensor_version(w)
        >>> _ = w.add_(1.0)
        >>> tensor_version(w) == before + 1
        True
        >>> with torch.inference_mode():
        ...     tensor_version(torch.zeros(1)) is None
        True
    """
    if t.is_inference():
        return None
    return t._version


class Cache:
    """Values kept for one module, one per slot: :meth:`get` makes a slot's value, or hands back
    the kept one while its tensors are the same objects, unchanged (version counter, storage,
    dtype, device), and its ``key`` and the inference mode are the same (see the module
    docstring for when nothing is kept).

    Examples:
        >>> cache, w = Cache(), torch.zeros(3)
        >>> twice = lambda: cache.get("twice", lambda: w * 2, tensors=[w])
        >>> with torch.no_grad():
        ...     first, again, _, changed = twice(), twice(), w.add_(1.0), twice()
        >>> first is again, changed is first, changed.tolist(), len(cache)
        (True, False, [2.0, 2.0, 2.0], 1)
        >>> p = torch.zeros(2, requires_grad=True)  # with gradients recorded: made afresh, not kept
        >>> cache.get("graph", lambda: p + 1, tensors=[p]) is cache.get("graph", lambda: p + 1, tensors=[p])
        False
    """

    def __init__(self) -> None:
        self._slots: dict[Hashable, tuple[tuple, list, Any]] = {}

    def get(self, slot: Hashable, make: Callable[[], Any], tensors: Sequence[Tensor] = (), key: Hashable = ()) -> Any:
        """``make()``, kept in ``slot`` for calls with the same ``tensors`` (unchanged) and ``key``.

        Args:
            slot: where the value is kept; a slot holds one value, the last one made.
            make: computes the value from ``tensors`` (and whatever ``key`` stands for).
            tensors: the tensors the value is derived from, watched for in-place changes.
            key: anything else the value depends on (sizes, dtypes, flags), compared by ``==``.

        Examples:
            >>> cache = Cache()
            >>> cache.get("grid", lambda: "4 x 4", key=(4, 4)), cache.get("grid", lambda: "8 x 8", key=(8, 8))
            ('4 x 4', '8 x 8')
        """
        kept = self._slots.get(slot)
        if not tensors:  # the common case of the message stages: nothing to watch
            full = (key, torch.is_inference_mode_enabled())
            if kept is not None and kept[0] == full:
                return kept[2]
            value = make()
            self._slots[slot] = (full, [], value)
            return value
        if records_graph(*tensors):
            return make()
        found = []
        for t in tensors:
            version = tensor_version(t)
            if version is None:
                return make()
            found.append((version, t.data_ptr(), t.dtype, t.device))
        full = (key, torch.is_inference_mode_enabled(), tuple(found))
        if kept is not None and kept[0] == full and all(ref() is t for ref, t in zip(kept[1], tensors, strict=True)):
            return kept[2]
        value = make()
        self._slots[slot] = (full, [weakref.ref(t) for t in tensors], value)
        return value

    def __contains__(self, slot: Hashable) -> bool:
        return slot in self._slots

    def __len__(self) -> int:
        return len(self._slots)

    def slots(self) -> list[Hashable]:
        """The slots that hold a value.

        Examples:
            >>> cache = Cache()
            >>> _ = cache.get(("bank", 0), lambda: 1)
            >>> cache.slots()
            [('bank', 0)]
        """
        return list(self._slots)

    def clear(self) -> None:
        """Drop every kept value (they are made again when next asked for).

        Examples:
            >>> cache = Cache()
            >>> _ = cache.get("a", lambda: 1)
            >>> cache.clear()
            >>> len(cache)
            0
        """
        self._slots.clear()


def clear_caches(*modules: nn.Module) -> None:
    """Empty the :class:`Cache` of each of ``modules`` and of their submodules (an attribute
    ``cache``). Caches hold nothing learned; their values are made again when next needed.
    Called without modules it does nothing: torchparse keeps nothing process-wide.

    Examples:
        >>> from torchparse.testing import toy_model
        >>> model = toy_model()
        >>> _ = model.crf.pairwise()
        >>> with torch.no_grad():
        ...     _ = model.crf.pairwise()
        >>> len(model.crf.cache) > 0
        True
        >>> clear_caches(model)
        >>> len(model.crf.cache)
        0
    """
    for module in modules:
        if not isinstance(module, nn.Module):
            raise ValueError(f"clear_caches takes modules, got {type(module).__name__}")
        for sub in module.modules():
            cache = getattr(sub, "cache", None)
            if isinstance(cache, Cache):
                cache.clear()
