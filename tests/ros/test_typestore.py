"""msg_defs round trips: rclpy serialize -> rosbags deserialize -> rosbags serialize -> rclpy."""

from __future__ import annotations

import numpy as np
import pytest
import rclpy.serialization as rs

from geocond_ros.typestore import project_type_names, project_typestore


def fill_message(msg, rng: np.random.Generator, depth: int = 0):
    """Fill an rclpy message instance with random values for every field; returns it."""
    for name, typ in msg.get_fields_and_field_types().items():
        setattr(msg, name, _random_value(msg, name, typ, rng, depth))
    return msg


_INTS = {"uint8": (0, 255), "int8": (-128, 127), "uint16": (0, 65535), "int16": (-32768, 32767),
         "uint32": (0, 2**32 - 1), "int32": (-(2**31), 2**31 - 1), "uint64": (0, 2**62), "int64": (-(2**62), 2**62),
         "octet": (0, 255), "char": (0, 127), "byte": (0, 255)}


def _scalar(typ: str, rng: np.random.Generator):
    if typ in _INTS:
        lo, hi = _INTS[typ]
        v = int(rng.integers(lo, hi, endpoint=True))
        return bytes([v]) if typ in ("octet", "byte") else v
    if typ == "float":
        return float(np.float32(rng.normal()))
    if typ == "double":
        return float(rng.normal())
    if typ == "boolean":
        return bool(rng.integers(0, 2))
    if typ == "string":
        return "".join(rng.choice(list("abcxyz_/019"), size=int(rng.integers(1, 12))))
    return None


def _random_value(msg, name, typ, rng, depth):
    current = getattr(msg, name)
    base = typ.split("<")[-1].rstrip(">") if typ.startswith("sequence<") else typ.split("[")[0]
    is_seq = typ.startswith("sequence<")
    fixed = "[" in typ and not is_seq
    if is_seq or fixed:
        n = int(typ.split("[")[1].rstrip("]")) if fixed else int(rng.integers(1, 4))
        if _scalar(base, rng) is not None:
            vals = [_scalar(base, rng) for _ in range(n)]
            if base in ("octet", "byte"):
                return b"".join(vals) if not fixed else vals
            if isinstance(current, np.ndarray) or hasattr(current, "typecode"):
                return type(current)(current.typecode, vals) if hasattr(current, "typecode") else np.array(vals, dtype=current.dtype)
            return vals
        cls = _class_of(base)
        return [fill_message(cls(), rng, depth + 1) for _ in range(n)]
    if _scalar(base, rng) is not None:
        return _scalar(base, rng)
    return fill_message(type(current)(), rng, depth + 1)


def _class_of(base: str):
    import importlib

    pkg, name = base.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _rclpy_class(fullname: str):
    import importlib

    pkg, _, name = fullname.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def test_all_project_messages_registered():
    names = project_type_names()
    assert set(names) == {f"msg_defs/msg/{n}" for n in (
        "ImageBatch", "CameraHeadIteration", "BackboneOutput", "EdgeReliability",
        "EdgeReliabilityArray", "PoseGraphEstimate", "CaptureRequest", "FramePoses")}
    store = project_typestore()
    assert all(n in store.types for n in names)


@pytest.mark.parametrize("fullname", project_type_names())
@pytest.mark.parametrize("seed", [0, 1])
def test_rclpy_rosbags_roundtrip(fullname: str, seed: int):
    store = project_typestore()
    cls = _rclpy_class(fullname)
    original = fill_message(cls(), np.random.default_rng(seed))
    assert original != cls(), "the filler must change every message from its defaults"
    raw = rs.serialize_message(original)
    decoded = store.deserialize_cdr(raw, fullname)
    # field-by-field comparison through rosbags' view of the same bytes
    _assert_same(original, decoded)
    again = bytes(store.serialize_cdr(decoded, fullname))
    assert len(again) == len(raw)
    back = rs.deserialize_message(again, cls)
    assert back == original


def _assert_same(rc, rb, path: str = "msg"):
    """rclpy message ``rc`` and rosbags dataclass ``rb`` hold equal contents."""
    for name in rc.get_fields_and_field_types():
        a, b = getattr(rc, name), getattr(rb, name)
        where = f"{path}.{name}"
        if hasattr(a, "get_fields_and_field_types"):
            _assert_same(a, b, where)
        elif isinstance(a, (list, tuple)) and a and hasattr(a[0], "get_fields_and_field_types"):
            assert len(a) == len(b), where
            for k, (x, y) in enumerate(zip(a, b)):
                _assert_same(x, y, f"{where}[{k}]")
        elif isinstance(a, (bytes, bytearray)):
            assert bytes(a) == np.asarray(b, dtype=np.uint8).tobytes(), where
        elif isinstance(a, (str, bool, int, float)) and not isinstance(b, np.ndarray):
            assert a == b, where
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=where)


def test_edge_decision_constants_match_rosbags():
    from msg_defs.msg import EdgeReliability

    rb = project_typestore().types["msg_defs/msg/EdgeReliability"]
    for name in ("KEEP", "REFINE", "PRUNE", "REQUEST_VIEWS"):
        assert getattr(EdgeReliability, name) == getattr(rb, name)


@pytest.mark.parametrize("fullname", project_type_names())
def test_decode_cdr_reads_what_rclpy_writes_including_its_trailing_padding(fullname: str):
    from geocond_ros.typestore import decode_cdr

    cls = _rclpy_class(fullname)
    filled = fill_message(cls(), np.random.default_rng(3))
    _assert_same(filled, decode_cdr(rs.serialize_message(filled), fullname))
    # rclpy serialises some default messages with 4-8 bytes after the last field (valid CDR that
    # Typestore.deserialize_cdr refuses as a size mismatch); the node's decoder must accept them
    raw = bytes(rs.serialize_message(cls()))
    _assert_same(cls(), decode_cdr(raw, fullname))
    _assert_same(cls(), decode_cdr(raw + bytes(16), fullname))


def test_decode_cdr_refuses_what_is_not_cdr():
    from msg_defs.msg import BackboneOutput

    from geocond_ros.conversions import make_header
    from geocond_ros.typestore import decode_cdr

    raw = bytes(rs.serialize_message(BackboneOutput(header=make_header(5, "world"), frame_ids=[1, 2])))
    with pytest.raises(ValueError, match="not CDR"):
        decode_cdr(b"\x07\x07" + raw[2:], "msg_defs/msg/BackboneOutput")
    with pytest.raises(ValueError, match="not CDR"):
        decode_cdr(b"", "msg_defs/msg/BackboneOutput")
    for cut in (10, 20, 30, 50):  # truncated inside a number, a string, the header, a sequence
        with pytest.raises(ValueError, match=r"^msg_defs/msg/BackboneOutput: malformed CDR \((error|SerdeError)"):
            decode_cdr(raw[:cut], "msg_defs/msg/BackboneOutput")
