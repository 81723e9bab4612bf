"""Per-frame masks held packed: one bit a pixel (``np.packbits``) instead of a byte.

:class:`MaskStore` is the ``frame -> (H, W) bool`` mapping of the masker's masks and of the run's
output masks (``RunState.masks``): a long clip holds one mask per frame, 76.8 kB each at 320 x
240 as bool arrays, 9.6 kB packed. Reads unpack (a fresh array each time: writing into it does not
change the store; store a new mask to change one); arrays that are not boolean are held as
given, so the store returns exactly what was put in.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, MutableMapping

import numpy as np


class MaskStore(MutableMapping):
    """frame -> (H, W) bool mask, packed 8 pixels a byte (a dict's interface and order)."""

    def __init__(self, masks: Mapping | Iterable | None = None):
        self._held: dict = {}
        if masks is not None:
            self.update(masks)

    @staticmethod
    def of(masks) -> MaskStore:
        """``masks`` as a MaskStore: a copy of a store (packed entries are shared, never written),
        a dict packed."""
        if isinstance(masks, MaskStore):
            return masks.copy()
        return MaskStore(masks)

    def __setitem__(self, frame, mask) -> None:
        mask = np.asarray(mask)
        if mask.dtype == bool:
            self._held[frame] = (mask.shape, np.packbits(mask, axis=None))
        else:
            self._held[frame] = (None, mask.copy())

    def __getitem__(self, frame) -> np.ndarray:
        shape, data = self._held[frame]
        if shape is None:
            return data.copy()
        n = int(np.prod(shape))
        return np.unpackbits(data, count=n).view(bool).reshape(shape)

    def __delitem__(self, frame) -> None:
        del self._held[frame]

    def __iter__(self):
        return iter(self._held)

    def __len__(self) -> int:
        return len(self._held)

    def __contains__(self, frame) -> bool:
        return frame in self._held

    def copy(self) -> MaskStore:
        out = MaskStore()
        out._held = dict(self._held)
        return out

    def memory_bytes(self) -> int:
        """Bytes of the held (packed) arrays."""
        return sum(int(d.nbytes) for _, d in self._held.values())

    def __repr__(self) -> str:
        return f"MaskStore({len(self)} masks, {self.memory_bytes() / 1024:.0f} kB packed)"
