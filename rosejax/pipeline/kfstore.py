"""The keyframe store in bounded memory: every keyframe's image, pseudo-depth, confidence and
static mask, the newest few in memory and the older ones' images and depths on disk.

A long clip makes a keyframe every few frames and the back end (bundle adjustment, the wide-
baseline reseed, the refinement views) reads them all at the end; the online loop only writes
them. So the store holds each keyframe compactly and exactly (what it returns is bit for bit what
was put in):

- the image as uint8 when the float32 image is ``uint8 / 255`` (as the front end makes it: 3 bytes
  a pixel instead of 12), else as given;
- the static mask packed one bit a pixel when it is 0 / 1 (4 bytes a pixel -> 1/8), else as given;
- the confidence as put in, with the masks it was zeroed on (``with_static(mask_confidence=True)``)
  kept as one packed "keep" bit a pixel and applied on reading (``confidence * keep``: the same
  float products);
- beyond the newest :data:`HOT_KEYFRAMES`, the image, depth and confidence in a
  :class:`SpillFile` (an unlinked temporary file: nothing is left behind, whatever ends the run).

Pickling a store (checkpoints, ``--record``) writes the spilled arrays into the pickle; loading it
spills them again into a new temporary file.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

#: keyframes whose arrays stay in memory (the newest); the others' go to the spill file
HOT_KEYFRAMES: int = 8


@dataclass(frozen=True)
class Keyframe:
    frame: int
    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
    depth: np.ndarray  # (H, W) pseudo-depth (0: none)
    confidence: np.ndarray  # (H, W) its confidence, zero on the motion mask
    static: np.ndarray  # (H, W) float32, 1 = static

    def rgb_u8(self) -> np.ndarray:
        return np.rint(self.rgb * 255).astype(np.uint8)


# --- arrays on disk -------------------------------------------------------------------------------


class SpillFile:
    """Arrays appended to an unlinked temporary file (``folder``: where; None: the system's
    temporary folder); each :meth:`put` returns a :class:`Spilled` handle that reads it back. An
    entry is never rewritten, so every store that shares the file sees its own arrays."""

    def __init__(self, folder: str | None = None):
        self.folder = folder
        self._f = None
        self.size = 0  # bytes written

    def _fd(self) -> int:
        if self._f is None:
            self._f = tempfile.TemporaryFile(prefix="rosejax-keyframes-", dir=self.folder)
        return self._f.fileno()

    def put(self, a: np.ndarray) -> Spilled:
        a = np.ascontiguousarray(a)
        fd, off = self._fd(), self.size
        view, done = memoryview(a).cast("B"), 0
        while done < len(view):
            done += os.pwrite(fd, view[done:], off + done)
        self.size += a.nbytes
        return Spilled(self, off, a.dtype.str, tuple(a.shape))

    def read_into(self, out: np.ndarray, offset: int) -> np.ndarray:
        view, done = memoryview(out).cast("B"), 0
        while done < len(view):
            n = os.preadv(self._fd(), [view[done:]], offset + done)
            if n <= 0:
                raise OSError(f"keyframe spill file: short read at {offset + done}")
            done += n
        return out

    def contents(self) -> bytes:
        return bytes(self.read_into(np.empty(self.size, np.uint8), 0)) if self.size else b""

    def __reduce__(self):
        folder = self.folder if self.folder is not None and os.path.isdir(self.folder) else None
        return _restore_spill, (folder, self.contents())

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def _restore_spill(folder, data: bytes) -> SpillFile:
    f = SpillFile(folder)
    if data:
        f.put(np.frombuffer(data, np.uint8))
    return f


@dataclass(frozen=True)
class Spilled:
    """An array in a :class:`SpillFile`."""

    file: SpillFile
    offset: int
    dtype: str
    shape: tuple

    def load(self) -> np.ndarray:
        return self.file.read_into(np.empty(self.shape, np.dtype(self.dtype)), self.offset)


def _load(a):
    return a.load() if isinstance(a, Spilled) else a


def _in_memory(a) -> int:
    return 0 if a is None or isinstance(a, Spilled) else int(a.nbytes)


# --- one keyframe, compact ----------------------------------------------------------------------


def _is_binary(a: np.ndarray) -> bool:
    """Every value +0.0 or 1.0 (bit for bit: -0.0 is not)."""
    return a.dtype == np.float32 and bool(np.all((a.view(np.uint32) == 0) | (a == 1.0)))


def _pack(mask: np.ndarray) -> np.ndarray:
    return np.packbits(mask, axis=None)


def _unpack(bits: np.ndarray, shape: tuple) -> np.ndarray:
    return np.unpackbits(bits, count=int(np.prod(shape))).view(bool).reshape(shape)


def _rgb_code(rgb: np.ndarray):
    """(held image, scaled): uint8 when ``rgb`` is exactly ``uint8 / 255`` in float32."""
    if rgb.dtype == np.float32 and np.all(np.isfinite(rgb)) and rgb.min(initial=0.0) >= 0 and rgb.max(initial=0.0) <= 1:
        u8 = np.rint(rgb * 255).astype(np.uint8)
        if np.array_equal((u8.astype(np.float32) / 255.0).view(np.uint32), rgb.view(np.uint32)):
            return u8, True
    return rgb, False


@dataclass(frozen=True)
class HeldKeyframe:
    """A keyframe as the store holds it (see the module doc)."""

    frame: int
    shape: tuple  # (H, W)
    rgb: object  # uint8 (rgb_scaled) or as given; in memory or Spilled
    rgb_scaled: bool
    depth: object
    confidence: object  # before ``keep``
    keep: np.ndarray | None  # packed: confidence kept where set (None: everywhere)
    static: np.ndarray  # packed bits (static_packed) or the float32 mask as given
    static_packed: bool

    @staticmethod
    def of(kf: Keyframe) -> HeldKeyframe:
        rgb, scaled = _rgb_code(np.asarray(kf.rgb))
        static = np.asarray(kf.static)
        packed = _is_binary(static)
        return HeldKeyframe(int(kf.frame), tuple(static.shape), rgb, scaled, np.asarray(kf.depth),
                            np.asarray(kf.confidence), None, _pack(static == 1.0) if packed else static, packed)

    @property
    def spilled(self) -> bool:
        return isinstance(self.depth, Spilled)

    def static_f32(self) -> np.ndarray:
        return _unpack(self.static, self.shape).astype(np.float32) if self.static_packed else self.static

    def confidence_f32(self) -> np.ndarray:
        conf = _load(self.confidence)
        return conf if self.keep is None else conf * _unpack(self.keep, self.shape).astype(np.float32)

    def rgb_u8(self) -> np.ndarray:
        rgb = _load(self.rgb)
        return rgb if self.rgb_scaled else np.rint(rgb * 255).astype(np.uint8)

    def rgb_f32(self) -> np.ndarray:
        rgb = _load(self.rgb)
        return rgb.astype(np.float32) / 255.0 if self.rgb_scaled else rgb

    def array(self, name: str) -> np.ndarray:
        """One of the Keyframe's arrays (rgb, depth, confidence, static), read alone."""
        return {"rgb": self.rgb_f32, "depth": lambda: _load(self.depth), "confidence": self.confidence_f32,
                "static": self.static_f32}[name]()

    def keyframe(self) -> Keyframe:
        return Keyframe(self.frame, self.rgb_f32(), _load(self.depth), self.confidence_f32(), self.static_f32())

    def spilled_to(self, spill: SpillFile) -> HeldKeyframe:
        if self.spilled:
            return self
        return dataclasses.replace(self, rgb=spill.put(self.rgb), depth=spill.put(self.depth),
                                   confidence=spill.put(self.confidence))

    def with_static(self, static: np.ndarray, mask_confidence: bool) -> HeldKeyframe:
        static = np.asarray(static)
        binary = _is_binary(static)
        held = _pack(static == 1.0) if binary else static
        if not mask_confidence:
            return dataclasses.replace(self, static=held, static_packed=binary)
        if binary:  # confidence * static: kept where static is 1 (0 / 1 products are exact)
            keep = static == 1.0 if self.keep is None else _unpack(self.keep, self.shape) & (static == 1.0)
            return dataclasses.replace(self, static=held, static_packed=binary, keep=_pack(keep))
        conf = self.confidence_f32() * static
        if isinstance(self.confidence, Spilled):  # a spilled keyframe stays on disk
            conf = self.confidence.file.put(conf)
        return dataclasses.replace(self, static=held, static_packed=binary, keep=None, confidence=conf)

    def memory_bytes(self) -> int:
        return sum(_in_memory(a) for a in (self.rgb, self.depth, self.confidence, self.keep, self.static))


class _Items(Sequence):
    """The store's keyframes as :class:`Keyframe` values, decoded (read back) one at a time."""

    def __init__(self, held: tuple):
        self._held = held

    def __len__(self) -> int:
        return len(self._held)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [h.keyframe() for h in self._held[i]]
        return self._held[i].keyframe()


@dataclass(frozen=True, eq=False)
class KeyframeStore:
    """Every keyframe, in the order added (see the module doc). ``held``: the keyframes as held
    (:class:`Keyframe` values given here are converted); ``hot``: how many of the newest keep
    their arrays in memory; ``spill``: the file the others' go to (made when first needed)."""

    held: tuple = ()
    hot: int = HOT_KEYFRAMES
    spill: SpillFile | None = field(default=None, repr=False)

    def __post_init__(self):
        if any(isinstance(k, Keyframe) for k in self.held):
            object.__setattr__(self, "held", tuple(HeldKeyframe.of(k) if isinstance(k, Keyframe) else k
                                                   for k in self.held))

    def __setstate__(self, state: dict):
        if "items" in state:  # a store pickled before the held layout: Keyframe values
            state = dict(held=tuple(HeldKeyframe.of(k) for k in state["items"]), hot=HOT_KEYFRAMES, spill=None)
        self.__dict__.update(state)

    @property
    def items(self) -> Sequence[Keyframe]:
        """The keyframes (decoded as they are read: iterate, don't keep them all)."""
        return _Items(self.held)

    @property
    def frames(self) -> list[int]:
        return [k.frame for k in self.held]

    def __len__(self) -> int:
        return len(self.held)

    def slot(self, frame: int) -> int | None:
        """The keyframe's index in the store (None: not a keyframe)."""
        for s, k in enumerate(self.held):
            if k.frame == frame:
                return s
        return None

    def get(self, frame: int) -> Keyframe | None:
        s = self.slot(frame)
        return None if s is None else self.held[s].keyframe()

    def rgb_u8(self, frame: int) -> np.ndarray | None:
        """Keyframe ``frame``'s image as uint8 (None: not a keyframe), without decoding the rest."""
        s = self.slot(frame)
        return None if s is None else self.held[s].rgb_u8()

    def array(self, frame: int, name: str) -> np.ndarray | None:
        """Keyframe ``frame``'s ``name`` array (rgb, depth, confidence, static) as its Keyframe has it,
        read alone (None: not a keyframe)."""
        s = self.slot(frame)
        return None if s is None else self.held[s].array(name)

    def added(self, kf: Keyframe) -> KeyframeStore:
        held, spill = list(self.held) + [HeldKeyframe.of(kf)], self.spill
        for i in range(max(len(held) - max(self.hot, 0), 0)):
            if not held[i].spilled:
                spill = spill if spill is not None else SpillFile()
                held[i] = held[i].spilled_to(spill)
        return KeyframeStore(tuple(held), self.hot, spill)

    def with_static(self, frame: int, static: np.ndarray, *, mask_confidence: bool) -> KeyframeStore:
        """Keyframe ``frame`` with a new static mask; ``mask_confidence``: its confidence is zeroed
        on the new mask too (a mover's pseudo-depth is meaningless)."""
        s = self.slot(frame)
        held = list(self.held)
        held[s] = held[s].with_static(static, mask_confidence)
        return KeyframeStore(tuple(held), self.hot, self.spill)

    def memory_bytes(self) -> int:
        """Bytes of the arrays held in memory (the spilled ones are on disk: :meth:`disk_bytes`)."""
        return sum(k.memory_bytes() for k in self.held)

    def disk_bytes(self) -> int:
        return 0 if self.spill is None else self.spill.size
