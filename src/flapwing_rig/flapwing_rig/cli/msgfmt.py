"""Messages to YAML/CSV text and YAML values into messages (the rosidl_runtime_py conventions).

``rosidl_runtime_py`` is not among the PyPI wheels; these functions give the same text as its
``message_to_yaml`` / ``message_to_csv`` (field order, ``'<array type: double[3]>'`` for
``--no-arr``, truncation with ``...``) and fill messages from YAML values like
``set_message_fields``, with errors that name the field and its type.
"""

from __future__ import annotations

import array
import sys
from collections import OrderedDict
from typing import Any

import numpy as np
import yaml

DEFAULT_TRUNCATE_LENGTH = 128


class FieldError(ValueError):
    """A YAML value does not fit the message: names the field, its type, and the valid fields."""


def _is_seq(value: Any) -> bool:
    return isinstance(value, list | tuple | array.array | np.ndarray)


def _type_str(t: Any) -> str:
    """Rosidl's type name of a slot type: ``double``, ``string``, ``std_msgs/msg/Header``."""
    kind = type(t).__name__
    if hasattr(t, 'typename'):  # BasicType
        return str(t.typename)
    if kind in ('UnboundedString', 'BoundedString'):
        return 'string'
    if kind in ('UnboundedWString', 'BoundedWString'):
        return 'wstring'
    if hasattr(t, 'namespaced_name'):  # NamespacedType
        return '/'.join(t.namespaced_name())
    if hasattr(t, 'name'):  # NamedType
        return str(t.name)
    return 'unknown'


def _abbreviate(value: Any, slot_type: Any) -> str:
    inner = _type_str(getattr(slot_type, 'value_type', None))
    kind = type(slot_type).__name__
    if kind == 'Array':
        return f'<array type: {inner}[{slot_type.size}]>'
    if kind == 'BoundedSequence':
        return f'<sequence type: {inner}[{slot_type.maximum_size}], length: {len(value)}>'
    if kind == 'UnboundedSequence':
        return f'<sequence type: {inner}, length: {len(value)}>'
    return 'unknown'


def _convert(value: Any, slot_type: Any, trunc: int | None, no_arr: bool, no_str: bool) -> Any:
    if isinstance(value, bytes):
        if trunc is not None and len(value) > trunc:
            return ''.join(chr(c) for c in value[:trunc]) + '...'
        return ''.join(chr(c) for c in value)
    if isinstance(value, str):
        if no_str:
            return f'<string length: <{len(value)}>>'
        if trunc is not None and len(value) > trunc:
            return value[:trunc] + '...'
        return value
    if _is_seq(value):
        if no_arr and slot_type is not None:
            return _abbreviate(value, slot_type)
        items = list(value)
        cut = trunc is not None and len(items) > trunc
        if cut:
            items = items[:trunc]
        out = [_convert(v, None, trunc, no_arr, no_str) for v in items]
        return [*out, '...'] if cut else out
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bool | int | float):
        return value
    return to_ordereddict(value, truncate_length=trunc, no_arr=no_arr, no_str=no_str)


def to_ordereddict(
    msg: Any, *, truncate_length: int | None = None, no_arr: bool = False, no_str: bool = False
) -> OrderedDict[str, Any]:
    """The message's fields in declaration order, recursively as plain data."""
    d: OrderedDict[str, Any] = OrderedDict()
    for name, slot in zip(msg.get_fields_and_field_types(), msg.SLOT_TYPES, strict=True):
        d[name] = _convert(getattr(msg, name), slot, truncate_length, no_arr, no_str)
    return d


class _Dumper(yaml.SafeDumper):
    pass


def _represent_od(dumper: yaml.SafeDumper, data: OrderedDict[str, Any]) -> Any:
    return dumper.represent_mapping('tag:yaml.org,2002:map', data.items())


_Dumper.add_representer(OrderedDict, _represent_od)


def to_yaml(
    msg: Any,
    *,
    truncate_length: int | None = DEFAULT_TRUNCATE_LENGTH,
    no_arr: bool = False,
    no_str: bool = False,
    flow_style: bool = False,
) -> str:
    """YAML text of a message (block style, as ``ros2 topic echo`` prints it before ``---``)."""
    data: Any
    if hasattr(msg, 'get_fields_and_field_types'):
        data = to_ordereddict(msg, truncate_length=truncate_length, no_arr=no_arr, no_str=no_str)
    else:  # a --field that selected a plain value
        data = _convert(msg, None, truncate_length, no_arr, no_str)
    return str(
        yaml.dump(
            data,
            Dumper=_Dumper,
            allow_unicode=True,
            width=sys.maxsize,
            default_flow_style=flow_style,
        )
    )


def to_csv(
    msg: Any,
    *,
    truncate_length: int | None = DEFAULT_TRUNCATE_LENGTH,
    no_arr: bool = False,
    no_str: bool = False,
) -> str:
    """Comma-separated values of every (recursive) field, in declaration order."""
    if not hasattr(msg, 'get_fields_and_field_types'):
        return _csv_value(msg, None, truncate_length, no_arr, no_str)
    parts = []
    for name, slot in zip(msg.get_fields_and_field_types(), msg.SLOT_TYPES, strict=True):
        parts.append(_csv_value(getattr(msg, name), slot, truncate_length, no_arr, no_str))
    return ','.join(parts)


def _csv_value(value: Any, slot: Any, trunc: int | None, no_arr: bool, no_str: bool) -> str:
    if _is_seq(value):
        if no_arr and slot is not None:
            return _abbreviate(value, slot)
        out = []
        for i, v in enumerate(value):
            if trunc is not None and i >= trunc:
                out.append('...')
                break
            out.append(_csv_value(v, None, trunc, no_arr, no_str))
        return ','.join(out)
    if isinstance(value, str):
        if no_str:
            return f'<string length: <{len(value)}>>'
        return value[:trunc] + '...' if trunc is not None and len(value) > trunc else value
    if isinstance(value, bool | bytes | float | int | np.number):
        return str(value)
    return to_csv(value, truncate_length=trunc, no_arr=no_arr, no_str=no_str)


def select_field(msg: Any, path: str) -> Any:
    """The sub-field ``a.b.c`` of a message (``--field``).

    Raises:
        FieldError: a part of the path is not a field (names the valid ones).
    """
    parts = [p for p in path.split('.') if p]
    if not parts:
        msg_ = f"Invalid field value '{path}'"
        raise FieldError(msg_)
    value = msg
    for i, part in enumerate(parts):
        fields = list(value.get_fields_and_field_types()) if hasattr(value, 'SLOT_TYPES') else []
        if part not in fields:
            where = '.'.join(parts[:i]) or type(msg).__name__
            valid = ', '.join(fields) if fields else 'none (not a message)'
            msg_ = f"Invalid field '{path}': '{part}' is not a field of {where}; fields: {valid}"
            raise FieldError(msg_)
        value = getattr(value, part)
    return value


def _full_type(msg: Any) -> str:
    mod = type(msg).__module__.split('.')
    return f'{mod[0]}/{mod[1]}/{type(msg).__name__}' if len(mod) >= 2 else type(msg).__name__


def fill_message(msg: Any, values: Any, *, path: str = '') -> Any:
    """Set the fields of ``msg`` from a YAML mapping (``ros2 topic pub`` / ``service call``).

    Raises:
        FieldError: an unknown field, or a value that does not fit the field's type (names the
            field path, the expected type and the valid fields).
    """
    if values is None:
        return msg
    if not isinstance(values, dict):
        msg_ = (
            f'{path or _full_type(msg)}: expected a mapping of fields '
            f'({", ".join(msg.get_fields_and_field_types())}), got {values!r}'
        )
        raise FieldError(msg_)
    fields = msg.get_fields_and_field_types()
    for key, value in values.items():
        where = f'{path}.{key}' if path else str(key)
        if key not in fields:
            from .common import closest

            msg_ = (
                f"'{where}' is not a field of {_full_type(msg)}; fields: {', '.join(fields)}"
                + closest(str(key), fields)
            )
            raise FieldError(msg_)
        current = getattr(msg, key)
        expected = fields[key]
        try:
            if hasattr(current, 'get_fields_and_field_types'):
                fill_message(current, value, path=where)
                continue
            if _is_seq(current) or expected.startswith('sequence') or '[' in expected:
                if not isinstance(value, list):
                    raise TypeError(f'expected a list, got {value!r}')
                setattr(msg, key, _list_value(msg, key, value, where))
                continue
            setattr(msg, key, _scalar(current, value, expected))
        except FieldError:
            raise
        except (TypeError, ValueError, AssertionError, OverflowError) as err:
            msg_ = f"field '{where}' ({expected}): cannot take {value!r}: {err}"
            raise FieldError(msg_) from None
    return msg


_INT_BOUNDS = {
    'int8': (-(2**7), 2**7 - 1),
    'uint8': (0, 2**8 - 1),
    'byte': (0, 2**8 - 1),
    'char': (0, 2**8 - 1),
    'int16': (-(2**15), 2**15 - 1),
    'uint16': (0, 2**16 - 1),
    'int32': (-(2**31), 2**31 - 1),
    'uint32': (0, 2**32 - 1),
    'int64': (-(2**63), 2**63 - 1),
    'uint64': (0, 2**64 - 1),
}


def _scalar(current: Any, value: Any, type_name: str = '') -> Any:
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise TypeError(f'expected true/false, got {type(value).__name__}')
        return value
    if isinstance(current, int) and not isinstance(current, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f'expected an integer, got {type(value).__name__}')
        lo, hi = _INT_BOUNDS.get(type_name, (None, None))
        if lo is not None and hi is not None and not lo <= value <= hi:
            raise ValueError(f'out of the {type_name} range {lo}..{hi}')
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f'expected a number, got {type(value).__name__}')
        return float(value)
    if isinstance(current, str):
        return str(value)
    return value


def _list_value(msg: Any, key: str, value: list[Any], where: str) -> Any:
    slot = dict(zip(msg.get_fields_and_field_types(), msg.SLOT_TYPES, strict=True))[key]
    inner = getattr(slot, 'value_type', None)
    if inner is not None and hasattr(inner, 'namespaces'):
        import importlib

        mod = importlib.import_module('.'.join(inner.namespaces))
        cls = getattr(mod, inner.name)
        return [fill_message(cls(), v, path=f'{where}[{i}]') for i, v in enumerate(value)]
    return value
