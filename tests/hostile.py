"""Hypothesis strategies for hostile messages (shared by the loop and the service fuzz tests)."""

from hypothesis import strategies as st

from cds_service.service.protocol import MAX_JSON_BYTES, encode_json

_VALID_POSITION = b"[-0.3, 0.1, 0.0]"


def _nest(depth: int, inner: bytes = b"0") -> bytes:
    return b"[" * depth + inner + b"]" * depth


def _target_with(field: str, value: bytes) -> bytes:
    """A target whose ``field`` holds ``value`` (JSON text); a valid position otherwise."""
    if field == "position":
        return b'{"v": 1, "position": %s}' % value
    if field == "v":
        return b'{"v": %s, "position": %s}' % (value, _VALID_POSITION)
    return b'{"v": 1, "position": %s, "%s": %s}' % (_VALID_POSITION, field.encode(), value)


def _number_in(field: str, number: bytes) -> bytes:
    """``number`` where ``field`` wants one: the first coordinate of a vector, or the scalar itself."""
    if field in ("position", "object"):
        return _target_with(field, b"[%s, 0.1, 0.0]" % number)
    if field == "quat":
        return _target_with(field, b"[%s, 0, 0, 1]" % number)
    return _target_with(field, number)


# Numbers that are invalid wherever they stand (position: outside the workspace; object: beyond 100 m;
# stamp: years off Unix time; seq: not an integer or beyond 2**53; quat: not unit).
_huge_numbers = st.one_of(
    st.sampled_from([b"1e300", b"-1e308", b"1e400", b"5e15", b"100.000001"]),
    st.integers(min_value=17, max_value=400).map(lambda n: b"9" * n),
    st.tuples(st.floats(101.0, 1e308), st.booleans()).map(lambda t: repr(-t[0] if t[1] else t[0]).encode()),
)


def hostile_targets(unix_now: float):
    """Targets invalid on every input key: sizes, depths, magnitudes, bools for numbers, stale or future stamps."""
    fields = st.sampled_from(["position", "object", "stamp", "seq", "quat"])
    return st.one_of(
        # sizes around the cap
        st.integers(MAX_JSON_BYTES - 64, 3 * MAX_JSON_BYTES).map(lambda n: _target_with("pad", b'"' + b"x" * n + b'"')),
        # depths
        st.integers(1, 6000).map(lambda d: _target_with("position", _nest(d))),
        st.integers(1, 6000).map(lambda d: _target_with("object", _nest(d))),
        # magnitudes, where a position, object, stamp, seq or quaternion belongs
        st.tuples(fields, _huge_numbers).map(lambda t: _number_in(*t)),
        # bools where numbers belong
        st.tuples(st.sampled_from(["v", "seq", "stamp", "position"]), st.sampled_from([b"true", b"false"])).map(
            lambda t: _number_in(*t) if t[0] == "position" else _target_with(*t)
        ),
        # stale and future stamps (Unix time: the loop runs in real time)
        st.floats(2.001, 1e10).map(lambda age: encode_json({"position": [-0.3, 0.1, 0.0], "stamp": unix_now - age})),
        st.floats(2.001, 1e10).map(
            lambda ahead: encode_json({"position": [-0.3, 0.1, 0.0], "stamp": unix_now + ahead})
        ),
    )
