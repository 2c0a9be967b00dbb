"""A synthetic Tello video stream: test-pattern frames encoded as the Tello sends them.

For the video peer of the tests (``tests/support/peers/tello_video_peer.py``)
and ``scripts/bench_video.py``: RGB frames (:func:`clip_frames`) encoded
with PyAV's ``libx264`` into H.264 Annex-B access units (:func:`encode_clip`:
SPS and PPS before each IDR frame, no B frames, ``tune=zerolatency``), each
cut into the Tello's 1460-byte datagrams (:func:`datagrams`); see
:mod:`drivers.vehicles.tello_video` for the wire format. Needs the ``tello``
extra (PyAV).
"""

from __future__ import annotations

import fractions

import numpy as np

from drivers.vehicles.tello_video import DATAGRAM_SIZE, import_av

__all__ = ["clip_frames", "encode_clip", "datagrams"]


def clip_frames(n: int, width: int = 320, height: int = 240, seed: int = 0) -> list[np.ndarray]:
    """``n`` RGB uint8 frames: a grey random texture panning, a blue ramp, a moving square.

    The texture gives the encoder real work (no flat picture); each frame
    differs from the next, so a frame mix-up shows in the PSNR.
    """
    rng = np.random.default_rng(seed)
    tile = rng.integers(0, 256, size=(height // 8 + 1, width // 8 + 2, 1), dtype=np.uint8)
    texture = np.repeat(np.repeat(tile, 8, axis=0), 8, axis=1).repeat(3, axis=2)  # grey 8x8 blocks
    yy, xx = np.mgrid[0:height, 0:width]
    out = []
    for k in range(n):
        shift = (2 * k) % 8
        img = texture[:height, shift:shift + width].copy()
        img[..., 2] = (img[..., 2] // 2 + (xx + yy + 6 * k) % 128).astype(np.uint8)
        s = max(8, height // 6)
        x0 = (7 * k) % (width - s)
        y0 = (3 * k) % (height - s)
        img[y0:y0 + s, x0:x0 + s] = (255, 255, 255)
        out.append(img)
    return out


def encode_clip(frames: list[np.ndarray], fps: int = 30, gop: int | None = None,
                bit_rate: int | None = None, crf: int = 18) -> list[bytes]:
    """Encode RGB frames with PyAV's ``libx264``: one Annex-B access unit per frame, in order.

    ``gop`` frames between IDR frames (default ``fps``: one a second);
    ``bit_rate`` [bit/s] (default: x264's constant quality ``crf``).
    """
    av = import_av()
    h, w = frames[0].shape[:2]
    enc = av.CodecContext.create("libx264", "w")
    enc.width, enc.height, enc.pix_fmt = w, h, "yuv420p"
    enc.framerate = fractions.Fraction(fps, 1)
    enc.time_base = fractions.Fraction(1, fps)
    enc.gop_size = gop if gop is not None else fps
    enc.max_b_frames = 0
    opts = {"preset": "ultrafast", "tune": "zerolatency"}   # SPS/PPS at each IDR (no global)
    if bit_rate is not None:
        enc.bit_rate = bit_rate
    else:
        opts["crf"] = str(crf)
    enc.options = opts
    units = []
    for k, img in enumerate(frames):
        f = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        f.pts = k
        units.extend(bytes(p) for p in enc.encode(f))
    units.extend(bytes(p) for p in enc.encode(None))
    if len(units) != len(frames):
        raise RuntimeError(f"expected one access unit per frame, got {len(units)} for "
                           f"{len(frames)} frames")
    return units


def datagrams(unit: bytes, size: int = DATAGRAM_SIZE) -> list[bytes]:
    """One access unit cut as the Tello cuts it: full datagrams, then a shorter last one.

    (A unit of a multiple of ``size`` bytes ends on a full datagram; the
    receiver's parser then ends that frame when the next one starts.)
    """
    return [unit[i:i + size] for i in range(0, len(unit), size)]
