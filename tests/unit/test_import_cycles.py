"""No import cycles among the modules of src/ (issue 28), read from the source with ``ast``.

Every ``import`` and ``from ... import`` anywhere in a module (top level or inside a function:
a lazy import still ties the two modules together) is an edge to the module it names; the
strongly connected groups of that graph with more than one module are the cycles. Run this file
as a script to print them: ``python tests/unit/test_import_cycles.py``.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# Cycles known when this test was written, each being removed by its owner (issue 28); any
# other cycle fails the test. Remove an entry when its cycle is gone.
KNOWN_CYCLES: frozenset[frozenset[str]] = frozenset(
    {
        frozenset({'flapwing_sim.tools.validate', 'flapwing_sim.tools.validate_report'}),
        frozenset({'flapwing_sim.core.identify.diagnosis', 'flapwing_sim.core.identify.fit'}),
        frozenset({'flapwing_rig.graph', 'flapwing_rig.launch_file'}),
    }
)


def module_files(src: Path = ROOT / 'src') -> dict[str, Path]:
    """Dotted module name -> file, for every Python package under ``src/<pkg>/<pkg>``."""
    mods: dict[str, Path] = {}
    for pkg in sorted(p for p in src.iterdir() if p.is_dir()):
        for path in sorted(pkg.rglob('*.py')):
            rel = path.relative_to(pkg).with_suffix('')
            if rel.parts[0] != pkg.name:
                continue  # setup.py, tests beside the package
            parts = list(rel.parts[:-1] if rel.name == '__init__' else rel.parts)
            mods['.'.join(parts)] = path
    return mods


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Edges module -> modules of this tree it imports."""
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        package = name.split('.') if path.name == '__init__.py' else name.split('.')[:-1]
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ''
                if node.level:
                    up = package[: len(package) - (node.level - 1)]
                    base = '.'.join([*up, base] if base else up)
                targets = [base, *(f'{base}.{a.name}' for a in node.names)]
            for target in targets:
                while target and target not in mods:
                    target = target.rpartition('.')[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Strongly connected groups of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, edges = work[-1]
            nxt = next(edges, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = len(index)
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.add(member)
                    if member == node:
                        break
                if len(group) > 1:
                    found.append(frozenset(group))
    return found


def test_no_import_cycles_but_the_known_ones() -> None:
    found = cycles(import_graph(module_files()))
    new = [sorted(c) for c in found if c not in KNOWN_CYCLES]
    assert not new, f'import cycles: {new}'


def test_a_cycle_is_found() -> None:
    # The check can fail: a two-module loop is a cycle; a module that only imports it is not.
    graph = {'a': {'b'}, 'b': {'a'}, 'c': {'a'}}
    assert cycles(graph) == [frozenset({'a', 'b'})]


if __name__ == '__main__':
    groups = cycles(import_graph(module_files()))
    print(f'{len(groups)} import cycles')
    for group in groups:
        print('  ' + ' <-> '.join(sorted(group)))
    sys.exit(0)
