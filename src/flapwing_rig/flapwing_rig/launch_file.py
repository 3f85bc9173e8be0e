"""Read a ROS 2 launch file in the YAML frontend format into graph-runner process specs.

The subset of ``launch``/``launch_ros`` that the project's launch files use, read the way the
real frontend reads it (``launch_yaml`` entities, ``launch_ros`` ``node`` attributes):

* ``arg`` (name, default, description, choice), ``let`` (name, value);
* ``node`` (pkg, exec, name, namespace, args, ros_args, param: name/value (nested) or from,
  remap: from/to, respawn, respawn_delay, respawn_max_retries, output, launch-prefix, env,
  if/unless), ``executable`` (cmd, name, args, respawn..., output, launch-prefix, env,
  if/unless);
* ``group`` (scoped, forwarding, children, if/unless), ``push_ros_namespace`` /
  ``push-ros-namespace`` (namespace), ``include`` (file, arg: name/value, if/unless);
* substitutions ``$(var N)``, ``$(env N [DEFAULT])``, ``$(find-pkg-share P)``,
  ``$(find-pkg-prefix P)``, ``$(dirname)``, ``$(filename)``, nested.

Any other tag, attribute or substitution refuses the file with a :class:`LaunchError` naming it
and the file, instead of running something different from what ``ros2 launch`` would. The
runner's supervision (readiness patterns, the rig stopped first, a programme that ends the run)
is not part of the launch format: :data:`SUPERVISION` adds it per executable. It imports no ROS
Python module.
"""

from __future__ import annotations

import os
import re
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from .graph import GraphError, ProcessSpec

# Supervision of the project's executables by (package, executable): what `bench` did from its
# own graph files. `ready` is awaited in the output before the next process starts.
SUPERVISION: dict[tuple[str, str], dict[str, Any]] = {
    ('flapwing_rig', 'live'): {'ready': 'Foxglove WebSocket'},
    ('flapwing_rig', 'rig'): {'ready': 'activated', 'stop_first': True},
    ('flapwing_rig', 'recorder'): {'ready': 'recording|Recording'},
    ('flapwing_rig', 'freq_sweep'): {'ends_graph': True},
    ('flapwing_sim', 'simulator'): {'ready': 'simulating at'},
    ('flapwing_sim', 'estimator'): {'ready': 'comparing '},
    ('flapwing_sim', 'morphing'): {'ready': 'following'},
}
# the device processes print their pty (or the --link path) once it is open
_DEVICE_EXECUTABLES = {'virtual_rig', 'emulated_mcu'}

_NODE_KEYS = {
    'pkg', 'exec', 'name', 'namespace', 'args', 'ros_args', 'param', 'remap', 'respawn',
    'respawn_delay', 'respawn_max_retries', 'output', 'launch-prefix', 'env', 'if', 'unless',
    'exec_name',
}  # fmt: skip
_EXECUTABLE_KEYS = {
    'cmd', 'name', 'args', 'respawn', 'respawn_delay', 'respawn_max_retries', 'output',
    'launch-prefix', 'env', 'if', 'unless',
}  # fmt: skip
_SUBST = re.compile(r'\$\(([^()$]*)\)')


class LaunchError(GraphError):
    """A launch file the runner refuses (unsupported tag, missing argument, bad value)."""


@dataclass(frozen=True)
class LaunchArgument:
    """A declared ``arg``."""

    name: str
    default: str | None
    description: str = ''
    choices: tuple[str, ...] = ()


@dataclass
class _Scope:
    values: dict[str, str]
    namespace: str = ''
    file: Path = field(default_factory=Path)


@dataclass
class LaunchGraph:
    """What a launch file describes: processes in start order and its declared arguments."""

    specs: list[ProcessSpec]
    arguments: list[LaunchArgument]


def parse_launch_arguments(items: Sequence[str]) -> dict[str, str]:
    """``name:=value`` command-line arguments into a mapping.

    Raises:
        LaunchError: an item is not of that form.
    """
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition(':=')
        if not sep or not name:
            msg = f"malformed launch argument '{item}', expected format '<name>:=<value>'"
            raise LaunchError(msg)
        out[name] = value
    return out


def _package_prefix(pkg: str, file: Path) -> str:
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        return str(get_package_prefix(pkg))
    except PackageNotFoundError:
        msg = f"{file}: package '{pkg}' not found (in $(find-pkg-...))"
        raise LaunchError(msg) from None


def substitute(text: Any, scope: _Scope) -> str:
    """Resolve the substitutions in one attribute value (innermost first)."""
    s = str(text)
    while True:
        m = _SUBST.search(s)
        if m is None:
            return s
        parts = m[1].split()
        if not parts:
            msg = f'{scope.file}: empty substitution $() in {text!r}'
            raise LaunchError(msg)
        kind, rest = parts[0], parts[1:]
        if kind == 'var' and len(rest) == 1:
            if rest[0] not in scope.values:
                known = ', '.join(sorted(scope.values)) or 'none'
                msg = (
                    f"{scope.file}: launch configuration '{rest[0]}' does not exist "
                    f'(declared: {known})'
                )
                raise LaunchError(msg)
            value = scope.values[rest[0]]
        elif kind == 'env' and len(rest) in (1, 2):
            value = os.environ.get(rest[0], rest[1] if len(rest) == 2 else '')
            if len(rest) == 1 and rest[0] not in os.environ:
                msg = f"{scope.file}: environment variable '{rest[0]}' is not set ($(env))"
                raise LaunchError(msg)
        elif kind == 'find-pkg-prefix' and len(rest) == 1:
            value = _package_prefix(rest[0], scope.file)
        elif kind == 'find-pkg-share' and len(rest) == 1:
            value = str(Path(_package_prefix(rest[0], scope.file)) / 'share' / rest[0])
        elif kind == 'dirname' and not rest:
            value = str(scope.file.parent)
        elif kind == 'filename' and not rest:
            value = str(scope.file)
        else:
            msg = (
                f"{scope.file}: substitution '$({m[1]})' is not supported by the flapwing "
                'launch runner (var, env, find-pkg-share, find-pkg-prefix, dirname, filename)'
            )
            raise LaunchError(msg)
        s = s[: m.start()] + value + s[m.end() :]


def _bool(value: str, what: str, scope: _Scope) -> bool:
    v = value.strip().lower()
    if v in ('true', '1'):
        return True
    if v in ('false', '0'):
        return False
    msg = f"{scope.file}: {what} must be true/false (or 1/0), got '{value}'"
    raise LaunchError(msg)


def _condition(entity: Mapping[str, Any], scope: _Scope) -> bool:
    if 'if' in entity and not _bool(substitute(entity['if'], scope), "'if'", scope):
        return False
    return not (
        'unless' in entity and _bool(substitute(entity['unless'], scope), "'unless'", scope)
    )


def _check_keys(tag: str, entity: Mapping[str, Any], allowed: set[str], scope: _Scope) -> None:
    unknown = sorted(set(entity) - allowed)
    if unknown:
        msg = (
            f"{scope.file}: attribute '{unknown[0]}' of <{tag}> is not supported by the flapwing "
            f'launch runner (supported: {", ".join(sorted(allowed))})'
        )
        raise LaunchError(msg)


def _join_ns(base: str, ns: str) -> str:
    if ns.startswith('/'):
        return ns.rstrip('/') or '/'
    if not ns:
        return base
    return (base.rstrip('/') + '/' + ns).rstrip('/') if base else '/' + ns.strip('/')


def _params(items: Any, scope: _Scope, prefix: str = '') -> tuple[list[str], dict[str, Any]]:
    files: list[str] = []
    values: dict[str, Any] = {}
    if not isinstance(items, list):
        msg = f'{scope.file}: <param> must be a list of entries'
        raise LaunchError(msg)
    for p in items:
        if not isinstance(p, dict):
            msg = f'{scope.file}: <param> entry {p!r} is not a mapping'
            raise LaunchError(msg)
        if 'from' in p:
            _check_keys('param', p, {'from', 'allow_substs'}, scope)
            files.append(substitute(p['from'], scope))
            continue
        _check_keys('param', p, {'name', 'value', 'param', 'type'}, scope)
        if 'type' in p:
            msg = f"{scope.file}: attribute 'type' of <param> is not supported"
            raise LaunchError(msg)
        name = prefix + substitute(p['name'], scope)
        if 'param' in p:
            f, v = _params(p['param'], scope, name + '.')
            files += f
            values.update(v)
        elif 'value' in p:
            values[name] = _value(p['value'], scope)
        else:
            msg = f"{scope.file}: <param name='{name}'> has no value"
            raise LaunchError(msg)
    return files, values


def _value(value: Any, scope: _Scope) -> Any:
    if isinstance(value, list):
        return [_value(v, scope) for v in value]
    if isinstance(value, str):
        return substitute(value, scope)
    return value


def _env(items: Any, scope: _Scope) -> dict[str, str]:
    out = {}
    for e in items or []:
        _check_keys('env', e, {'name', 'value'}, scope)
        out[substitute(e['name'], scope)] = substitute(e['value'], scope)
    return out


def _respawn(entity: Mapping[str, Any], scope: _Scope) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if 'respawn' in entity:
        out['respawn'] = _bool(substitute(entity['respawn'], scope), "'respawn'", scope)
    if 'respawn_delay' in entity:
        out['respawn_delay'] = float(substitute(entity['respawn_delay'], scope))
    if 'respawn_max_retries' in entity:
        out['respawn_max_retries'] = int(substitute(entity['respawn_max_retries'], scope))
    return out


def _supervise(spec: ProcessSpec) -> ProcessSpec:
    extra = dict(SUPERVISION.get((spec.package, spec.executable), {}))
    if spec.executable in _DEVICE_EXECUTABLES:
        args = list(spec.args)
        link = args[args.index('--link') + 1] if '--link' in args[:-1] else None
        extra['ready'] = (re.escape(link) + '|' if link else '') + '/dev/pts/'
    return replace(spec, **extra) if extra else spec


def _node(e: Mapping[str, Any], scope: _Scope) -> ProcessSpec:
    _check_keys('node', e, _NODE_KEYS, scope)
    for key in ('pkg', 'exec'):
        if key not in e:
            msg = f"{scope.file}: <node> needs '{key}'"
            raise LaunchError(msg)
    pkg, exe = substitute(e['pkg'], scope), substitute(e['exec'], scope)
    name = substitute(e['name'], scope) if 'name' in e else exe
    ns = _join_ns(scope.namespace, substitute(e.get('namespace', ''), scope))
    files, values = _params(e.get('param', []), scope)
    ros = []
    for r in e.get('remap', []) or []:
        _check_keys('remap', r, {'from', 'to'}, scope)
        ros += ['-r', f'{substitute(r["from"], scope)}:={substitute(r["to"], scope)}']
    if 'ros_args' in e:
        ros += shlex.split(substitute(e['ros_args'], scope))
    prefix = shlex.split(substitute(e.get('launch-prefix', ''), scope))
    spec = ProcessSpec(
        name=name,
        package=pkg,
        executable=exe,
        args=tuple(shlex.split(substitute(e.get('args', ''), scope))),
        parameters=values,
        params_files=tuple(files),
        namespace=ns or None,
        extra_ros_args=tuple(ros),
        prefix=tuple(prefix),
        env=_env(e.get('env'), scope),
        **_respawn(e, scope),
    )
    return _supervise(spec)


def _executable(e: Mapping[str, Any], scope: _Scope) -> ProcessSpec:
    _check_keys('executable', e, _EXECUTABLE_KEYS, scope)
    if 'cmd' not in e:
        msg = f"{scope.file}: <executable> needs 'cmd'"
        raise LaunchError(msg)
    cmd = shlex.split(substitute(e['cmd'], scope))
    cmd += shlex.split(substitute(e.get('args', ''), scope))
    path = Path(cmd[0])
    # <prefix>/lib/<pkg>/<exe>: supervised like the same executable started by `ros2 run`
    pkg = path.parent.name if path.parent.parent.name == 'lib' else ''
    spec = ProcessSpec(
        name=substitute(e['name'], scope) if 'name' in e else path.name,
        package=pkg,
        executable=path.name,
        args=tuple(cmd[1:]),
        is_node=False,
        command=tuple(cmd[:1]),
        prefix=tuple(shlex.split(substitute(e.get('launch-prefix', ''), scope))),
        env=_env(e.get('env'), scope),
        **_respawn(e, scope),
    )
    return _supervise(spec)


def _entities(items: Any, scope: _Scope, graph: LaunchGraph, top: bool) -> None:
    if not isinstance(items, list):
        msg = f'{scope.file}: expected a list of entities, got {type(items).__name__}'
        raise LaunchError(msg)
    for item in items:
        if not isinstance(item, dict) or len(item) != 1:
            msg = f'{scope.file}: each entity must be a mapping with one key (its tag): {item!r}'
            raise LaunchError(msg)
        tag, e = next(iter(item.items()))
        e = e or {}
        if tag == 'arg':
            _check_keys('arg', e, {'name', 'default', 'description', 'choice'}, scope)
            name = str(e['name'])
            choices = tuple(str(c['value']) for c in e.get('choice', []) or [])
            if name not in scope.values:
                if 'default' not in e:
                    msg = (
                        f"{scope.file}: required launch argument '{name}' was not given "
                        f'(pass {name}:=VALUE)'
                        + (f'; {e["description"]}' if e.get('description') else '')
                    )
                    raise LaunchError(msg)
                scope.values[name] = substitute(e['default'], scope)
            if choices and scope.values[name] not in choices:
                msg = (
                    f"{scope.file}: argument '{name}' is '{scope.values[name]}', not one of "
                    f'{", ".join(choices)}'
                )
                raise LaunchError(msg)
            if name not in {a.name for a in graph.arguments}:
                graph.arguments.append(
                    LaunchArgument(name, e.get('default'), str(e.get('description', '')), choices)
                )
            continue
        if not isinstance(e, dict):
            msg = f'{scope.file}: <{tag}> must be a mapping'
            raise LaunchError(msg)
        if tag in ('node', 'executable', 'group', 'include') and not _condition(e, scope):
            continue
        if tag == 'let':
            _check_keys('let', e, {'name', 'value'}, scope)
            scope.values[str(e['name'])] = substitute(e['value'], scope)
        elif tag == 'node':
            graph.specs.append(_node(e, scope))
        elif tag == 'executable':
            graph.specs.append(_executable(e, scope))
        elif tag in ('push_ros_namespace', 'push-ros-namespace'):
            _check_keys(tag, e, {'namespace'}, scope)
            scope.namespace = _join_ns(scope.namespace, substitute(e['namespace'], scope))
        elif tag == 'group':
            _check_keys('group', e, {'scoped', 'forwarding', 'children', 'if', 'unless'}, scope)
            scoped = _bool(str(e.get('scoped', 'true')), "'scoped'", scope)
            inner = _Scope(dict(scope.values), scope.namespace, scope.file) if scoped else scope
            _entities(e.get('children', []), inner, graph, False)
        elif tag == 'include':
            _check_keys('include', e, {'file', 'arg', 'if', 'unless'}, scope)
            path = Path(substitute(e['file'], scope))
            if not path.is_absolute():
                path = scope.file.parent / path
            values = dict(scope.values)
            for a in e.get('arg', []) or []:
                _check_keys('arg', a, {'name', 'value'}, scope)
                values[str(a['name'])] = substitute(a['value'], scope)
            sub = _Scope(values, scope.namespace, path)
            _entities(_root(path), sub, graph, False)
        else:
            msg = (
                f'{scope.file}: tag <{tag}> is not supported by the flapwing launch runner '
                '(supported: arg, let, node, executable, group, push_ros_namespace, include)'
            )
            raise LaunchError(msg)


def _root(path: Path) -> Any:
    if path.suffixes[-2:] != ['.launch', '.yaml'] and path.suffix not in ('.yaml', '.yml'):
        msg = f'{path}: only launch files in the YAML format (*.launch.yaml) are supported'
        raise LaunchError(msg)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        msg = f'cannot read launch file {path}: {err}'
        raise LaunchError(msg) from None
    if not isinstance(data, dict) or set(data) != {'launch'}:
        msg = f"{path}: a YAML launch file has one root key, 'launch'"
        raise LaunchError(msg)
    return data['launch']


def is_launch_file(path: Path) -> bool:
    """True when ``path`` is a YAML file whose root key is ``launch``."""
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return False
    return isinstance(data, dict) and 'launch' in data


def read_launch(path: Path, arguments: Mapping[str, str] | None = None) -> LaunchGraph:
    """Read a launch file with ``arguments`` (``name -> value``) into process specs.

    Raises:
        LaunchError: an unsupported tag/attribute/substitution, a missing argument or a bad
            value (the message names it and the file).
    """
    path = Path(path).resolve()
    given = dict(arguments or {})
    graph = LaunchGraph([], [])
    scope = _Scope(dict(given), '', path)
    _entities(_root(path), scope, graph, True)
    declared = {a.name for a in graph.arguments}
    unknown = sorted(set(given) - declared)
    if unknown:
        msg = (
            f"{path}: argument '{unknown[0]}' is not declared by the launch file "
            f'(declared: {", ".join(sorted(declared)) or "none"})'
        )
        raise LaunchError(msg)
    names = [s.name for s in graph.specs]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        msg = f"{path}: two processes are named '{dupes[0]}' (give each a distinct name)"
        raise LaunchError(msg)
    return graph
