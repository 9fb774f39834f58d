"""The fast path of the library's controllers: the same forward without per-call input validation.

A :class:`CheckedModule` validates its input in ``forward`` (shape, dtype and, through the bases, finiteness: the
last is a host synchronisation, ``bool(isfinite(x).all())``). Its tensors were checked once, when it was built or
loaded. :meth:`CheckedModule.unchecked` returns a copy whose forward skips the per-call checks, so it needs no host
synchronisation and traces whole under ``torch.compile(fullgraph=True)`` and ``torch.export``; the export of
:mod:`sdeoc_torch.export` uses it. Its input contract is the caller's: float ``(B, n)`` states, finite (a NaN
or inf state gives an unspecified control instead of a ValidationError).
"""

from __future__ import annotations

import copy
import itertools
from typing import TypeVar

from torch import nn

__all__ = ["CheckedModule", "unchecked"]

_M = TypeVar("_M", bound=nn.Module)


class CheckedModule(nn.Module):
    """An ``nn.Module`` whose forward checks its input unless :attr:`checks_inputs` is False.

    Subclasses read ``self.checks_inputs`` in ``forward`` (and in the methods it calls) and skip their per-call
    checks when it is False. Set only by :meth:`unchecked`, on a copy.
    """

    #: False on the copies :meth:`unchecked` returns
    checks_inputs: bool = True

    def unchecked(self: _M) -> _M:
        """This module, and every :class:`CheckedModule` inside it, without per-call input validation.

        A copy that shares this module's parameters and buffers (no tensor is copied: training or loading into
        one changes both); the original keeps validating. Outputs are those of the validated forward for valid
        input. See :func:`unchecked` for any module.
        """
        return unchecked(self)


def unchecked(module: _M) -> _M:
    """``module`` without per-call validation in its :class:`CheckedModule` parts (shared tensors, see
    :meth:`CheckedModule.unchecked`); a module with no such part comes back as a copy that behaves the same."""
    # deepcopy with every parameter and buffer pre-entered in the memo: the copy's modules are new objects (so the
    # flag can differ) while its tensors are the original ones
    shared = {id(t): t for t in itertools.chain(module.parameters(), module.buffers())}
    fast = copy.deepcopy(module, shared)
    for sub in fast.modules():
        if isinstance(sub, CheckedModule):
            sub.checks_inputs = False
    return fast
