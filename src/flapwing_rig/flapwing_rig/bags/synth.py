"""Random messages of any registered type, and a field-by-field comparison.

Support for tests and benchmarks: :func:`random_message` fills every field of a rosbags message
class (rosbags classes have no defaults) from a seeded generator, and
:func:`message_differences` compares a rosbags message with a message decoded by any other
reader (e.g. ``mcap_ros2``) attribute by attribute, walking the type definition.
"""

from __future__ import annotations

import math
import string
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from rosbags.interfaces import Nodetype

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

_INT_RANGE = {
    'int8': (-(2**7), 2**7 - 1),
    'uint8': (0, 2**8 - 1),
    # ROS 2 byte/char are octets, but rosbags packs them as signed int8: stay in 0..127.
    'byte': (0, 2**7 - 1),
    'char': (0, 2**7 - 1),
    'int16': (-(2**15), 2**15 - 1),
    'uint16': (0, 2**16 - 1),
    'int32': (-(2**31), 2**31 - 1),
    'uint32': (0, 2**32 - 1),
    'int64': (-(2**63), 2**63 - 1),
    'uint64': (0, 2**64 - 1),
}
_NP_DTYPE = {
    **{k: getattr(np, k) for k in _INT_RANGE if k not in {'byte', 'char'}},
    'byte': np.uint8,
    'char': np.uint8,
    'float32': np.float32,
    'float64': np.float64,
    'bool': np.bool_,
}
_TIME = 'builtin_interfaces/msg/Time'
_CHARS = string.ascii_letters + string.digits + ' _/-.'


def _scalar(base: str, rng: np.random.Generator) -> Any:
    if base == 'bool':
        return bool(rng.integers(0, 2))
    if base in _INT_RANGE:
        lo, hi = _INT_RANGE[base]
        # Mostly the extremes' neighbourhood and zero: where sign/width bugs show.
        pick = int(rng.integers(0, 4))
        if pick < 3:
            return (lo, hi, 0)[pick]
        dtype = np.uint64 if lo == 0 else np.int64
        return int(rng.integers(lo, hi, endpoint=True, dtype=dtype))
    if base in {'float32', 'float64'}:
        roll = rng.random()
        value = (
            float('nan') if roll < 0.05 else float('inf') if roll < 0.08 else rng.normal(0, 100)
        )
        return float(np.float32(value)) if base == 'float32' else float(value)
    if base == 'string':
        return ''.join(rng.choice(list(_CHARS), size=int(rng.integers(0, 24))))
    msg = f'unsupported base type {base!r}'
    raise TypeError(msg)


def _array(base: str, n: int, rng: np.random.Generator) -> Any:
    if base == 'string':
        return [_scalar('string', rng) for _ in range(n)]
    values = [_scalar(base, rng) for _ in range(n)]
    return np.asarray(values, dtype=_NP_DTYPE[base])


def random_message(
    typestore: Typestore, msgtype: str, rng: np.random.Generator, *, max_len: int = 12
) -> object:
    """Build a message of ``msgtype`` with every field filled from ``rng``.

    Args:
        typestore: Store that knows the type.
        msgtype: Full type name.
        rng: Seeded generator (reproducible messages).
        max_len: Upper bound of unbounded sequence lengths.

    Returns:
        An instance of ``typestore.types[msgtype]``; numeric arrays are numpy arrays (as
        rosbags' serializer requires), floats include NaN and inf now and then.
    """
    if msgtype == _TIME:
        cls = typestore.types[msgtype]
        return cls(int(rng.integers(0, 2**31 - 1)), int(rng.integers(0, 10**9)))
    kwargs: dict[str, Any] = {}
    for name, (node, arg) in typestore.fielddefs[msgtype][1]:
        if node == Nodetype.BASE:
            kwargs[name] = _scalar(cast('tuple[str, int]', arg)[0], rng)
        elif node == Nodetype.NAME:
            kwargs[name] = random_message(typestore, cast('str', arg), rng, max_len=max_len)
        else:
            (sub_node, sub_arg), count = cast('tuple[tuple[int, Any], int]', arg)
            bound = count or max_len  # bounded sequence: its bound; unbounded: max_len
            n = count if node == Nodetype.ARRAY else int(rng.integers(0, bound + 1))
            if sub_node == Nodetype.BASE:
                kwargs[name] = _array(sub_arg[0], n, rng)
            else:
                kwargs[name] = [
                    random_message(typestore, sub_arg, rng, max_len=max_len) for _ in range(n)
                ]
    return typestore.types[msgtype](**kwargs)


def _same_scalar(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        fa, fb = float(a), float(b)
        return (math.isnan(fa) and math.isnan(fb)) or fa == fb
    if isinstance(a, (bytes, bytearray)) or isinstance(b, (bytes, bytearray)):
        return bytes(a) == bytes(b)
    return bool(a == b)


def message_differences(
    expected: object, actual: object, typestore: Typestore, msgtype: str, path: str = ''
) -> list[str]:
    """List every field where ``actual`` differs from ``expected`` (empty list: equal).

    ``expected`` is a rosbags message; ``actual`` may come from any reader exposing fields as
    attributes (sequences as lists, tuples, bytes or numpy arrays). Floats compare exactly,
    with NaN equal to NaN: a bag round trip must not change a single bit of a value.
    """
    diffs: list[str] = []
    for name, (node, arg) in typestore.fielddefs[msgtype][1]:
        where = f'{path}{name}'
        if not hasattr(actual, name):
            diffs.append(f'{where}: missing')
            continue
        exp, act = getattr(expected, name), getattr(actual, name)
        if node == Nodetype.BASE:
            if not _same_scalar(exp, act):
                diffs.append(f'{where}: {exp!r} != {act!r}')
        elif node == Nodetype.NAME:
            diffs.extend(message_differences(exp, act, typestore, cast('str', arg), f'{where}.'))
        else:
            (sub_node, sub_arg), _ = cast('tuple[tuple[int, Any], int]', arg)
            exp_list, act_list = list(exp), list(act)
            if len(exp_list) != len(act_list):
                diffs.append(f'{where}: length {len(exp_list)} != {len(act_list)}')
                continue
            for i, (e, a) in enumerate(zip(exp_list, act_list, strict=True)):
                if sub_node == Nodetype.BASE:
                    if not _same_scalar(e.item() if hasattr(e, 'item') else e, a):
                        diffs.append(f'{where}[{i}]: {e!r} != {a!r}')
                else:
                    diffs.extend(message_differences(e, a, typestore, sub_arg, f'{where}[{i}].'))
    return diffs
