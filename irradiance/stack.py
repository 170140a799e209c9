"""Exposure brackets: the :class:`Stack` container.

A stack holds N differently exposed images of one static scene, sorted by
exposure time (shortest first), with the metadata needed to calibrate and merge
them: bit depth, source paths and per-shot camera settings.

Loading from files (PNG/JPEG/TIFF 8/16-bit, RAW through rawpy, exposure times
from an argument, a times file or EXIF) is :func:`irradiance.load_stack`.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from ._errors import InputError

__all__ = ["Stack", "ShotMetadata"]


@dataclasses.dataclass(frozen=True)
class ShotMetadata:
    """Camera settings of one exposure, as far as they are known (None otherwise).

    Attributes:
        camera: make and model, e.g. ``"Canon PowerShot S3 IS"``.
        iso: ISO speed S (ISO 12232 arithmetic speed).
        f_number: aperture N (dimensionless f-number).
        exposure_time: the time the file's metadata states, seconds (may differ
            from the time the stack uses, if the caller overrode it).
    """

    camera: str | None = None
    iso: float | None = None
    f_number: float | None = None
    exposure_time: float | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class Stack:
    """An exposure bracket.

    Attributes:
        images: ``(N, H, W, C)`` ``uint8`` or ``uint16`` code values, or
            ``float32`` linear values in [0, 1] for RAW-like (``linear=True``) data.
        times: ``(N,)`` float64 exposure times Δt in seconds, strictly increasing.
        bit_depth: significant bits per code value (8 for JPEG/PNG, 10–16 for
            16-bit containers, the sensor's for RAW).
        paths: source file of each image (empty strings for in-memory stacks).
        metadata: one :class:`ShotMetadata` per image.
        linear: True for RAW data already linear in exposure (black and white
            levels applied); no response curve needs to be recovered.
        channels: channel names, ``("R", "G", "B")`` by default.

    The constructor validates shapes, dtypes and times and sorts the images by
    exposure time, shortest first.
    """

    images: np.ndarray
    times: np.ndarray
    bit_depth: int | None = None
    paths: tuple[str, ...] = ()
    metadata: tuple[ShotMetadata, ...] = ()
    linear: bool = False
    channels: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        images = np.asarray(self.images)
        if images.ndim == 3:  # (N, H, W): one channel
            images = images[..., None]
        if images.ndim != 4:
            raise InputError(
                f"images must have shape (N, H, W, C); got {images.shape}. "
                "Stack the exposures along a new first axis"
            )
        n = images.shape[0]
        if images.dtype == np.uint8:
            default_bits = 8
        elif images.dtype == np.uint16:
            default_bits = 16
        elif images.dtype.kind == "f" and self.linear:
            default_bits = 16
            images = images.astype(np.float32, copy=False)
            if not np.all(np.isfinite(images)):
                raise InputError("linear images hold NaN or Inf; clean the RAW data first")
        else:
            raise InputError(
                f"images must be uint8 or uint16 code values (or float32 with linear=True); "
                f"got {images.dtype}"
            )
        bit_depth = int(self.bit_depth if self.bit_depth is not None else default_bits)
        max_bits = 8 if images.dtype == np.uint8 else 16
        if not 1 <= bit_depth <= max_bits:
            raise InputError(f"bit_depth={bit_depth} does not fit {images.dtype} images (1..{max_bits})")
        if images.dtype.kind == "u" and bit_depth < max_bits and images.max(initial=0) >= (1 << bit_depth):
            raise InputError(
                f"bit_depth={bit_depth} but code values reach {int(images.max())}; "
                f"give the true bit depth (at least {int(images.max()).bit_length()})"
            )

        times = np.asarray(self.times, dtype=np.float64).reshape(-1)
        if times.shape != (n,):
            raise InputError(f"times has {times.size} entries for {n} images; give one exposure time per image")
        if not np.all(np.isfinite(times)) or np.any(times <= 0):
            raise InputError(f"exposure times must be positive seconds; got {times.tolist()}")
        order = np.argsort(times, kind="stable")
        times = times[order]
        if n > 1 and np.any(np.diff(times) <= 0):
            dup = times[np.flatnonzero(np.diff(times) <= 0)[0]]
            raise InputError(
                f"duplicate exposure time {dup:g} s; each image of a bracket needs a distinct time"
            )
        images = images[order]

        paths = tuple(str(p) for p in self.paths) or ("",) * n
        if len(paths) != n:
            raise InputError(f"paths has {len(paths)} entries for {n} images")
        paths = tuple(paths[i] for i in order)
        metadata = tuple(self.metadata) or (ShotMetadata(),) * n
        if len(metadata) != n:
            raise InputError(f"metadata has {len(metadata)} entries for {n} images")
        metadata = tuple(metadata[i] for i in order)
        c = images.shape[-1]
        channels = tuple(self.channels) if self.channels else (("R", "G", "B") if c == 3 else tuple(f"C{i}" for i in range(c)))
        if len(channels) != c:
            raise InputError(f"channels names {len(channels)} channels for images with {c}")

        for name, value in dict(images=images, times=times, bit_depth=bit_depth, paths=paths,
                                metadata=metadata, channels=channels).items():
            object.__setattr__(self, name, value)

    # Convenience views -----------------------------------------------------
    @property
    def count(self) -> int:
        return int(self.images.shape[0])

    @property
    def shape(self) -> tuple[int, int, int]:
        """(H, W, C) of one image."""
        return tuple(self.images.shape[1:])  # type: ignore[return-value]

    @property
    def levels(self) -> int:
        """Number of code values, 2**bit_depth."""
        return 1 << self.bit_depth

    @property
    def log_times(self) -> np.ndarray:
        return np.log(self.times)

    def subset(self, indices: Sequence[int]) -> "Stack":
        """A new stack of the chosen exposures (indices into the sorted order)."""
        idx = list(indices)
        return Stack(self.images[idx], self.times[idx], self.bit_depth,
                     tuple(self.paths[i] for i in idx), tuple(self.metadata[i] for i in idx),
                     self.linear, self.channels)

    def with_times(self, times: Sequence[float]) -> "Stack":
        """The same images with other exposure times (e.g. refined ratios)."""
        return Stack(self.images, np.asarray(times, dtype=np.float64), self.bit_depth,
                     self.paths, self.metadata, self.linear, self.channels)

    def __repr__(self) -> str:
        n, h, w, c = self.images.shape
        return (f"Stack({n} × {h}×{w}×{c} {self.images.dtype}, {self.bit_depth}-bit, "
                f"times {self.times[0]:g}…{self.times[-1]:g} s)")
