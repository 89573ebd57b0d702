"""Image reading that fails loudly: PNG, JPEG, binary PPM/PGM.

``cv2.imread`` hands back partly decoded images for some damaged files (libjpeg fills the rest of a
truncated JPEG with grey and only prints "Premature end of JPEG file"), and returns ``None`` with no
reason for others. Every reader here therefore checks the container before decoding and raises
:class:`UnreadableFileError`, naming the file and the reason, instead of returning filler pixels:

* PNG: signature, every chunk inside the file with a matching CRC-32, and a final ``IEND`` chunk;
* JPEG: starts with the SOI marker (FF D8) and ends with the EOI marker (FF D9);
* PPM / PGM (P6 / P5): header parsed here and the raster long enough; values above 8 bits are read
  big-endian as the Netpbm format specifies (callers that know better may swap the bytes).

Images are returned as numpy arrays in RGB channel order (not OpenCV's BGR).
"""
from __future__ import annotations

import logging
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger(__name__)

__all__ = ["UnreadableFileError", "read_image", "read_rgb", "read_depth_png", "read_pnm", "png_size", "image_size"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class UnreadableFileError(OSError):
    """A data file that is missing, truncated or corrupt. ``path`` and ``reason`` are kept."""

    def __init__(self, path: str | Path, reason: str):
        super().__init__(f"cannot read {path}: {reason}")
        self.path = Path(path)
        self.reason = reason


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise UnreadableFileError(path, "file does not exist") from None
    except OSError as e:
        raise UnreadableFileError(path, f"{type(e).__name__}: {e}") from None


def _check_png(data: bytes, path: Path) -> None:
    if not data.startswith(PNG_SIGNATURE):
        raise UnreadableFileError(path, "not a PNG file (bad signature)")
    pos = len(PNG_SIGNATURE)
    while pos + 12 <= len(data):
        length, ctype = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + length
        if end > len(data):
            raise UnreadableFileError(path, f"truncated PNG ({ctype!r} chunk runs past the end of the file)")
        (crc,) = struct.unpack(">I", data[end - 4 : end])
        if zlib.crc32(data[pos + 4 : end - 4]) != crc:
            raise UnreadableFileError(path, f"corrupt PNG (CRC mismatch in a {ctype!r} chunk)")
        if ctype == b"IEND":
            return
        pos = end
    raise UnreadableFileError(path, "truncated PNG (no IEND chunk)")


def _check_jpeg(data: bytes, path: Path) -> None:
    if not data.startswith(b"\xff\xd8"):
        raise UnreadableFileError(path, "not a JPEG file (no SOI marker)")
    # Some writers pad after EOI; anything else after the last scan means a cut-off file.
    if not data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9"):
        raise UnreadableFileError(path, "truncated JPEG (no EOI marker at the end)")


def _pnm_header(data: bytes, path: Path) -> tuple[int, int, int, int]:
    """(width, height, maxval, offset of the raster) of a binary P5/P6 file."""
    fields, pos, n = [], 2, len(data)
    while len(fields) < 3:
        while pos < n and (data[pos : pos + 1].isspace() or data[pos : pos + 1] == b"#"):
            if data[pos : pos + 1] == b"#":
                nl = data.find(b"\n", pos)
                pos = n if nl < 0 else nl + 1
            else:
                pos += 1
        start = pos
        while pos < n and data[pos : pos + 1].isdigit():
            pos += 1
        if start == pos:
            raise UnreadableFileError(path, "malformed PNM header (expected width, height and maxval)")
        fields.append(int(data[start:pos]))
    if pos >= n or not data[pos : pos + 1].isspace():
        raise UnreadableFileError(path, "malformed PNM header (no whitespace after maxval)")
    w, h, maxval = fields
    if w <= 0 or h <= 0 or not 0 < maxval < 65536:
        raise UnreadableFileError(path, f"malformed PNM header (width {w}, height {h}, maxval {maxval})")
    return w, h, maxval, pos + 1


def read_pnm(path: str | Path) -> np.ndarray:
    """A binary PGM (P5) as (H, W) or PPM (P6) as (H, W, 3), uint8 or (maxval > 255) uint16.

    16-bit samples are decoded big-endian, as the Netpbm specification says; the returned array is
    in native byte order.
    """
    path = Path(path)
    data = _read_bytes(path)
    magic = data[:2]
    if magic not in (b"P5", b"P6"):
        raise UnreadableFileError(path, f"not a binary PGM/PPM file (magic {magic!r}, expected b'P5' or b'P6')")
    w, h, maxval, offset = _pnm_header(data, path)
    c = 3 if magic == b"P6" else 1
    dtype = np.dtype(">u2") if maxval > 255 else np.dtype("u1")
    need = w * h * c * dtype.itemsize
    if len(data) - offset < need:
        raise UnreadableFileError(path, f"truncated PNM ({len(data) - offset} of {need} raster bytes)")
    arr = np.frombuffer(data, dtype, count=w * h * c, offset=offset).astype(dtype.newbyteorder("="))
    return arr.reshape(h, w, c) if c == 3 else arr.reshape(h, w)


def read_image(path: str | Path) -> np.ndarray:
    """Any PNG, JPEG or binary PPM/PGM, unchanged in depth: (H, W) or (H, W, C) in RGB(A) order.

    Raises:
        UnreadableFileError: missing, truncated, corrupt or undecodable file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".ppm", ".pgm", ".pnm"):
        return read_pnm(path)
    data = _read_bytes(path)
    if suffix == ".png":
        _check_png(data, path)
    elif suffix in (".jpg", ".jpeg"):
        _check_jpeg(data, path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UnreadableFileError(path, "OpenCV could not decode it")
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., [2, 1, 0, 3]]
    return np.ascontiguousarray(img)


def read_rgb(path: str | Path) -> np.ndarray:
    """An 8- or 16-bit colour (or grey, replicated) image as (H, W, 3) float32 in [0, 1]; alpha is dropped."""
    img = read_image(path)
    if img.dtype == np.uint8:
        out = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        out = img.astype(np.float32) / 65535.0
    else:
        raise UnreadableFileError(path, f"unsupported colour sample type {img.dtype} (expected uint8 or uint16)")
    if out.ndim == 2:
        out = np.repeat(out[..., None], 3, axis=2)
    return np.ascontiguousarray(out[..., :3])


def read_depth_png(path: str | Path, units_per_metre: float) -> np.ndarray:
    """A single-channel uint16 depth PNG as (H, W) float32 metres: value / units_per_metre, 0 = invalid.

    Refuses 8-bit or multi-channel files, which would otherwise give plausible-looking wrong depths.
    """
    img = read_image(path)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise UnreadableFileError(
            path, f"expected a single-channel uint16 depth image, got shape {img.shape} dtype {img.dtype}"
        )
    return img.astype(np.float32) / np.float32(units_per_metre)


def png_size(path: str | Path) -> tuple[int, int]:
    """(H, W) of a PNG from its IHDR chunk, without decoding the image."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise UnreadableFileError(path, f"{type(e).__name__}: {e}") from None
    if len(head) < 24 or not head.startswith(PNG_SIGNATURE) or head[12:16] != b"IHDR":
        raise UnreadableFileError(path, "not a PNG file (no IHDR chunk)")
    w, h = struct.unpack(">II", head[16:24])
    return h, w


# JPEG start-of-frame markers (baseline, progressive, lossless, ...): not DHT (C4), JPG (C8) or DAC (CC).
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(data: bytes, path: Path) -> tuple[int, int]:
    """(H, W) from the first start-of-frame segment of a JPEG."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise UnreadableFileError(path, f"corrupt JPEG (no marker at byte {pos})")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if marker in _SOF and pos + 9 <= len(data):
            h, w = struct.unpack(">HH", data[pos + 5 : pos + 9])
            return h, w
        pos += 2 + length
    raise UnreadableFileError(path, "corrupt JPEG (no start-of-frame segment)")


def image_size(path: str | Path) -> tuple[int, int]:
    """(H, W) of a PNG or JPEG after the container checks of :func:`read_image`, without decoding it.

    Raises:
        UnreadableFileError: missing, truncated or corrupt file, or another format.
    """
    path = Path(path)
    data = _read_bytes(path)
    suffix = path.suffix.lower()
    if suffix == ".png":
        _check_png(data, path)
        if data[12:16] != b"IHDR":
            raise UnreadableFileError(path, "corrupt PNG (no IHDR chunk first)")
        w, h = struct.unpack(">II", data[16:24])
        return h, w
    if suffix in (".jpg", ".jpeg"):
        _check_jpeg(data, path)
        return _jpeg_size(data, path)
    raise UnreadableFileError(path, f"image_size reads PNG and JPEG files, not {suffix!r}")
