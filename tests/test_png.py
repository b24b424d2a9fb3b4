"""PNG through Pillow: round trips of every pixel format, files matplotlib and Pillow's own writer made, the grey
levels of colour, and broken files as InputErrors naming the file."""
from __future__ import annotations

import io
import struct
import zlib

import matplotlib.image
import numpy as np
import pytest
from PIL import Image

from hfmpc.common import png
from hfmpc.common.errors import InputError

SHAPES = {"L": (), "LA": (2,), "RGB": (3,), "RGBA": (4,)}
CHANNELS = {"L": 1, "LA": 2, "RGB": 3, "RGBA": 4}


def _rewrite_chunk(data: bytes, kind: bytes, body: bytes) -> bytes:
    """Replace the first chunk of `kind`, with a correct CRC."""
    pos = 8
    while True:
        length, k = struct.unpack(">I4s", data[pos:pos + 8])
        if k == kind:
            new = struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
            return data[:pos] + new + data[pos + 12 + length:]
        pos += 12 + length


def _ihdr(width: int, height: int, depth: int, color_type: int, interlace: int = 0) -> bytes:
    return struct.pack(">IIBBBBB", width, height, depth, color_type, 0, 0, interlace)


@pytest.mark.parametrize("mode", ["L", "LA", "RGB", "RGBA"])
def test_round_trip_every_pixel_format(mode):
    rng = np.random.default_rng(len(mode))
    samples = rng.integers(0, 256, (6, 9) + SHAPES[mode], dtype=np.uint8)
    decoded = png.decode_png(png.encode_png(samples))
    assert decoded.shape == (6, 9, CHANNELS[mode])
    np.testing.assert_array_equal(decoded.reshape(samples.shape), samples)


@pytest.mark.parametrize("mode", ["L", "LA", "RGB", "RGBA"])
def test_our_files_read_the_same_with_matplotlib(tmp_path, mode):
    rng = np.random.default_rng(11 + len(mode))
    samples = rng.integers(0, 256, (8, 13) + SHAPES[mode], dtype=np.uint8)
    path = tmp_path / "x.png"
    png.write_png(path, samples)
    theirs = np.rint(matplotlib.image.imread(path) * 255).astype(np.uint8)
    if mode == "LA":    # matplotlib expands grey+alpha to RGBA
        theirs = theirs[..., [0, 3]]
    np.testing.assert_array_equal(theirs.reshape(samples.shape), samples)
    np.testing.assert_array_equal(png.read_png(path).reshape(samples.shape), samples)


def test_palette_round_trip_and_matplotlib_agree(tmp_path):
    rng = np.random.default_rng(5)
    palette = rng.integers(0, 256, (7, 3), dtype=np.uint8)
    index = rng.integers(0, 7, (10, 12), dtype=np.uint8)
    path = tmp_path / "p.png"
    png.write_png(path, index, palette=palette)
    ours = png.read_png(path)
    np.testing.assert_array_equal(ours, palette[index])
    theirs = np.rint(matplotlib.image.imread(path)[..., :3] * 255).astype(np.uint8)
    np.testing.assert_array_equal(theirs, palette[index])


@pytest.mark.parametrize("mode", ["L", "LA", "RGB", "RGBA", "P", "1"])
def test_reads_files_written_by_pillow_with_its_own_options(mode):
    rng = np.random.default_rng(len(mode) + 3)
    shape = {"L": (), "LA": (2,), "RGB": (3,), "RGBA": (4,), "P": (), "1": ()}[mode]
    samples = rng.integers(0, 256 if mode != "P" else 5, (17, 23) + shape, dtype=np.uint8)
    if mode == "P":
        image = Image.fromarray(samples, mode="P")
        palette = rng.integers(0, 256, (256, 3), dtype=np.uint8)
        image.putpalette(palette.ravel().tolist())
        expected = palette[samples]
    elif mode == "1":
        image = Image.fromarray(samples >= 128)
        expected = np.where(samples >= 128, 255, 0).astype(np.uint8)[..., None]
    else:
        image = Image.fromarray(samples, mode=mode)
        expected = samples.reshape(17, 23, -1)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=True)
    np.testing.assert_array_equal(png.decode_png(buffer.getvalue()), expected)


def test_an_interlaced_file_reads_like_a_plain_one():
    samples = np.random.default_rng(9).integers(0, 256, (11, 7, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(samples, mode="RGB").save(buffer, format="PNG", interlace=1)
    np.testing.assert_array_equal(png.decode_png(buffer.getvalue()), samples)


def test_grey_levels_of_colour_use_integer_bt601_luma_and_ignore_alpha():
    rgba = np.array([[[0, 0, 0, 10], [255, 255, 255, 0], [255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 3],
                      [100, 150, 200, 77]]], dtype=np.uint8)
    expected = [0, 255, 76, 150, 29, round(0.299 * 100 + 0.587 * 150 + 0.114 * 200)]
    assert png.grey_levels(rgba).tolist() == [expected]
    assert png.grey_levels(rgba[..., :3]).tolist() == [expected]
    grey_alpha = np.array([[[0, 255], [255, 0], [128, 7]]], dtype=np.uint8)
    assert png.grey_levels(grey_alpha).tolist() == [[0, 255, 128]]


def _valid() -> bytes:
    return png.encode_png(np.arange(12, dtype=np.uint8).reshape(3, 4))


def _sixteen_bit() -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000).save(buffer, format="PNG")
    return buffer.getvalue()


@pytest.mark.parametrize("data, reason", [
    (lambda: b"GIF89a" + _valid()[6:], "not a readable PNG"),
    (lambda: _valid()[:-30], "not a readable PNG"),        # cut inside the image data
    (lambda: _valid()[:40] + bytes([_valid()[40] ^ 1]) + _valid()[41:], "not a readable PNG"),
    (lambda: _rewrite_chunk(_valid(), b"IDAT", b"not zlib"), "not a readable PNG"),
    (lambda: _rewrite_chunk(_valid(), b"IHDR", _ihdr(4, 3, 8, 5)), "not a readable PNG"),
    (lambda: b"hello", "not a readable PNG"),
    (_sixteen_bit, "unsupported PNG pixel format"),
])
def test_bad_files_are_input_errors(data, reason):
    with pytest.raises(InputError, match=reason) as info:
        png.decode_png(data(), "bad.png")
    assert info.value.field == "image.path" and info.value.value == "bad.png"


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        png.read_png(tmp_path / "nope.png")


@pytest.mark.parametrize("samples, kwargs, field", [
    (np.zeros((2, 2), dtype=np.float64), {}, "samples"),
    (np.zeros((2, 2, 5), dtype=np.uint8), {}, "samples"),
    (np.zeros((0, 2), dtype=np.uint8), {}, "samples"),
    (np.full((2, 2), 4, dtype=np.uint8), {"palette": np.zeros((4, 3), dtype=np.uint8)}, "samples"),
    (np.zeros((2, 2), dtype=np.uint8), {"palette": np.zeros((4, 2), dtype=np.uint8)}, "palette"),
])
def test_writer_rejects_bad_input(samples, kwargs, field):
    with pytest.raises(InputError) as info:
        png.encode_png(samples, **kwargs)
    assert info.value.field == field
