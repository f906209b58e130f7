"""Writes the seed corpora of fuzz/corpus/ (committed; rerun only to change
them). Needs numpy, msgpack and openpi-client (in .venv) and Pillow:

    . scripts/env.sh && pip install pillow && python fuzz/make_seeds.py
"""

import base64
import io
import json
import pathlib
import struct
import zlib

import msgpack
import numpy as np
from openpi_client import msgpack_numpy
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parent / "corpus"
rng = np.random.default_rng(0)


def put(target: str, name: str, data: bytes) -> None:
    d = ROOT / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def encoded(arr: np.ndarray, fmt: str, **kw) -> bytes:
    out = io.BytesIO()
    Image.fromarray(arr).save(out, format=fmt, **kw)
    return out.getvalue()


rgb = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
images = {
    "rgb.png": encoded(rgb, "PNG"),
    "rgba.png": encoded(np.dstack([rgb, rgb[..., :1]]), "PNG"),
    "gray.png": encoded(rgb[..., 0], "PNG"),
    "palette.png": encoded(np.asarray(Image.fromarray(rgb).convert("P")), "PNG"),
    "gray16.png": encoded(rgb[..., 0].astype(np.uint16) * 257, "PNG"),
    "interlaced.png": encoded(rgb, "PNG", optimize=False),
    "baseline.jpg": encoded(rgb, "JPEG", quality=80),
    "progressive.jpg": encoded(rgb, "JPEG", quality=60, progressive=True),
    "gray.jpg": encoded(rgb[..., 0], "JPEG"),
}
for name, data in images.items():
    put("image_decode", name, data)
# A raw buffer: u16 height, u16 width, u16 channels, then the pixels.
put("image_decode", "raw-8x8x3", struct.pack("<HHH", 8, 8, 3) + bytes(8 * 8 * 3))


def msgpack_nd(arr: np.ndarray) -> dict:
    return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}


cam = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
state = rng.standard_normal(8).astype(np.float32)
act_mp = {"images": {"front": msgpack_nd(cam), "wrist": images["rgb.png"]}, "state": msgpack_nd(state),
          "client_timestamp": 1.5}
put("msgpack_numpy", "act", msgpack.packb(act_mp))
put("msgpack_numpy", "act-list-state", msgpack.packb({"images": {"front": msgpack_nd(cam)}, "state": [0.1] * 8}))
put("msgpack_numpy", "create", msgpack.packb({"task": "put the red cube in the basket", "mode": "adaptive", "seed": 3}))
for dt in ("<f4", "<f8", "<f2", "|u1", "|i1", "<i4", "<i8"):
    put("msgpack_numpy", f"array{dt[1:]}", msgpack.packb(msgpack_nd(np.arange(6).astype(dt).reshape(2, 3))))
put("msgpack_numpy", "scalar", msgpack.packb({b"__npgeneric__": True, b"data": b"\0\0\x80?", b"dtype": "<f4"}))

b64 = lambda b: base64.b64encode(b).decode()
raw = {"shape": [64, 64, 3], "data": b64(cam.tobytes())}
put("json_observation", "act-raw-b64", json.dumps({"images": {"front": raw, "wrist": raw}, "state": state.tolist()}).encode())
put("json_observation", "act-png", json.dumps({"images": {"front": b64(images["rgb.png"]), "wrist": {"encoded": b64(images["baseline.jpg"])}},
                                               "state": [0.0] * 8, "client_timestamp": 2.0}).encode())
put("json_observation", "act-list", json.dumps({"images": {"front": {"shape": [2, 2, 3], "data": list(range(12))}}, "state": [1, 2]}).encode())
put("json_observation", "create", json.dumps({"task": "stack the blocks", "mode": "forced:tr=1,vr=0", "seed": 1, "return_dreams": True}).encode())


def varint(n: int) -> bytes:
    out = b""
    while True:
        b = n & 0x7F
        n >>= 7
        out += bytes([b | (0x80 if n else 0)])
        if not n:
            return out


def field(num: int, wire: int, payload: bytes) -> bytes:
    key = varint(num << 3 | wire)
    return key + (varint(len(payload)) + payload if wire == 2 else payload)


def pb_image(camera: str, raw: bool) -> bytes:
    if raw:
        r = field(1, 0, varint(64)) + field(2, 0, varint(64)) + field(3, 0, varint(3)) + field(4, 2, cam.tobytes())
        data = field(3, 2, r)
    else:
        data = field(2, 2, images["rgb.png"])
    return field(1, 2, camera.encode()) + data


obs = (field(1, 2, pb_image("front", True)) + field(1, 2, pb_image("wrist", False))
       + field(2, 2, struct.pack("<8f", *state)) + field(3, 1, struct.pack("<d", 3.0)))
put("proto_observation", "act", field(1, 2, b"0123abcd") + field(2, 2, obs))
put("proto_observation", "create", field(1, 2, b"put the red cube in the basket") + field(2, 0, varint(1)) + field(4, 0, varint(7)))

libero = {"observation/image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
          "observation/wrist_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
          "observation/state": state, "prompt": "put the red cube in the basket"}
put("openpi_frame", "libero", msgpack_numpy.packb(libero))
aloha = {"images": {c: rng.integers(0, 256, (3, 24, 32), dtype=np.uint8)
                    for c in ("cam_high", "cam_left_wrist", "cam_right_wrist", "cam_low")},
         "state": np.zeros(14, dtype=np.float32)}
put("openpi_frame", "aloha", msgpack_numpy.packb(aloha))
droid = {"observation/exterior_image_1_left": rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
         "observation/wrist_image_left": rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
         "observation/joint_position": np.zeros(7, dtype=np.float64),
         "observation/gripper_position": np.zeros(1, dtype=np.float64), "prompt": "open the drawer",
         "endpoint": "infer", "session_id": "robot-7"}
put("openpi_frame", "droid", msgpack_numpy.packb(droid))
put("openpi_frame", "reset", msgpack_numpy.packb({"endpoint": "reset"}))
print("seeds written to", ROOT)
