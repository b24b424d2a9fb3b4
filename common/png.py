"""PNG occupancy images through Pillow: read as (H, W, C) uint8 samples, reduce to grey levels, write.

Read: 8-bit grey (C = 1), grey+alpha (2), RGB (3), RGBA (4), palette (expanded to its RGB entries, C = 3; any
transparency is ignored, like all alpha, see `grey_levels`) and bilevel (as grey 0 / 255). Anything else (16-bit
samples, CMYK, ...) and anything Pillow cannot decode (a wrong signature, a bad CRC, truncated data) is an
InputError naming the file.
"""
from __future__ import annotations

import io
import zlib
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from hfmpc.common.errors import InputError

_READ_MODES = {"L": "L", "LA": "LA", "RGB": "RGB", "RGBA": "RGBA", "P": "RGB", "1": "L"}   # as read → as returned
_WRITE_MODES = {1: "L", 2: "LA", 3: "RGB", 4: "RGBA"}                                       # channels → mode
# What Pillow raises on a broken file: SyntaxError for a bad signature or CRC, OSError for truncated data,
# zlib.error and ValueError for corrupt image data, DecompressionBombError for absurd sizes.
_DECODE_ERRORS = (UnidentifiedImageError, SyntaxError, OSError, ValueError, zlib.error, Image.DecompressionBombError)


def read_png(path: str | Path) -> np.ndarray:
    """Decode the PNG file at `path` into (H, W, C) uint8 samples (palette expanded to RGB)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError("image.path", str(path), f"cannot read the image: {exc.strerror or exc}") from None
    return decode_png(data, str(path))


def decode_png(data: bytes, source: str = "<bytes>") -> np.ndarray:
    """Decode PNG bytes into (H, W, C) uint8 samples; `source` names the file in errors."""
    try:
        with Image.open(io.BytesIO(data), formats=("PNG",)) as image:
            image.load()
            if image.mode not in _READ_MODES:
                raise InputError("image.path", source, f"unsupported PNG pixel format {image.mode!r}: expected 8-bit "
                                                       f"grey, grey+alpha, RGB, RGBA, palette or bilevel")
            samples = np.asarray(image.convert(_READ_MODES[image.mode]), dtype=np.uint8)
    except _DECODE_ERRORS as exc:
        raise InputError("image.path", source, f"not a readable PNG image: {exc}") from None
    return samples[..., None] if samples.ndim == 2 else samples


def grey_levels(samples: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey level of decoded samples.

    Grey is kept as is; colour becomes its ITU-R BT.601 luma round(0.299 R + 0.587 G + 0.114 B) in integer
    arithmetic, so pure black stays 0 and pure white stays 255 exactly. Alpha is ignored: in a map the colour is the
    data and transparency only presentation.
    """
    s = np.asarray(samples)
    if s.dtype != np.uint8 or s.ndim != 3 or s.shape[2] not in (1, 2, 3, 4):
        raise InputError("samples", f"shape={s.shape}, dtype={s.dtype}", "expected (H, W, 1..4) uint8 samples")
    if s.shape[2] <= 2:
        return s[..., 0].copy()
    rgb = s[..., :3].astype(np.uint32)
    return ((299 * rgb[..., 0] + 587 * rgb[..., 1] + 114 * rgb[..., 2] + 500) // 1000).astype(np.uint8)


def write_png(path: str | Path, samples: np.ndarray, *, palette: np.ndarray | None = None) -> None:
    Path(path).write_bytes(encode_png(samples, palette=palette))


def encode_png(samples: np.ndarray, *, palette: np.ndarray | None = None) -> bytes:
    """PNG bytes of uint8 samples (H, W) or (H, W, C), C in 1..4; with `palette` (K, 3) uint8, samples (H, W) are
    indices into it."""
    s = np.asarray(samples)
    if s.ndim == 2:
        s = s[..., None]
    if s.dtype != np.uint8 or s.ndim != 3 or s.shape[2] not in _WRITE_MODES or 0 in s.shape:
        raise InputError("samples", f"shape={np.shape(samples)}, dtype={s.dtype}",
                         "expected non-empty (H, W) or (H, W, 1..4) uint8 samples")
    if palette is None:
        image = Image.fromarray(s[..., 0] if s.shape[2] == 1 else s, mode=_WRITE_MODES[s.shape[2]])
    else:
        p = np.asarray(palette)
        if p.dtype != np.uint8 or p.ndim != 2 or p.shape[1] != 3 or not 1 <= len(p) <= 256:
            raise InputError("palette", f"shape={p.shape}, dtype={p.dtype}", "expected (1..256, 3) uint8 RGB entries")
        if s.shape[2] != 1 or int(s.max()) >= len(p):
            raise InputError("samples", f"max index {int(s.max())}", f"palette samples must be (H, W) indices "
                                                                     f"below {len(p)}")
        image = Image.fromarray(s[..., 0], mode="P")
        image.putpalette(p.ravel().tolist())
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()
