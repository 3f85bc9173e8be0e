"""Every ``docs/…``, ``tests/…``, ``config/…`` and ``scripts/…`` path named in the tree exists.

Scanned: every text file under ``src/``, ``docs/`` and ``scripts/``, and ``README.md`` (issue 28:
a reader who follows a reference must find the file). A path is a token of path characters in
which one of those four folder names is a segment. How a token resolves:

* ``docs/x``, ``tests/x``, ``scripts/x``: from the repository root.
* ``config/x`` alone: a package's config folder, ``src/<pkg>/config/x`` (the package of the
  naming file first, then any package: the README and the docs say ``config/rig.yaml`` for the
  rig package's file).
* ``src/<pkg>/config/x``, ``<pkg>/config/x`` and the installed forms ``share/<pkg>/config/x``,
  ``install/<pkg>/share/<pkg>/config/x``: the source file ``src/<pkg>/config/x``.
* another leading folder that is in the repository (``firmware/tests/x``): from the root; one that
  is not (a temporary ``stage/tests/...`` of a test) is not a path of this tree and is skipped.
* ``path::name`` (a pytest node id): the file must exist and contain ``name``.

Templates and globs (``{}``, ``<>``, ``*``, ``$``) and URLs are skipped.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCANNED_DIRS = ('src', 'docs', 'scripts')
SCANNED_FILES = ('README.md',)
PREFIXES = ('docs', 'tests', 'config', 'scripts')
PREFIXES_SET = set(PREFIXES)
SKIPPED_DIR_NAMES = {'__pycache__', '.ruff_cache', '.mypy_cache', '.pytest_cache'}
BINARY_SUFFIXES = {'.png', '.jpg', '.gif', '.mcap', '.db3', '.elf', '.hex', '.o', '.pyc', '.bin'}
# A token: path characters, with ``::`` allowed for pytest node ids.
TOKEN = re.compile(r'[A-Za-z0-9_./{}<>*$~:+-]+')
TEMPLATE_CHARS = set('{}<>*$~')
# Fewer paths than this means the scan itself broke (e.g. a regex that matches nothing).
MIN_PATHS = 100


def _scanned_files() -> list[Path]:
    files = [ROOT / name for name in SCANNED_FILES if (ROOT / name).is_file()]
    for top in SCANNED_DIRS:
        for path in sorted((ROOT / top).rglob('*')):
            parts = set(path.relative_to(ROOT).parts)
            if (
                not path.is_file()
                or parts & SKIPPED_DIR_NAMES
                or any(p.endswith('.egg-info') for p in parts)
                or path.suffix in BINARY_SUFFIXES
            ):
                continue
            files.append(path)
    return files


def _package_of(path: Path) -> str | None:
    rel = path.relative_to(ROOT).parts
    return rel[1] if len(rel) > 2 and rel[0] == 'src' else None


def _packages() -> list[str]:
    return sorted(p.name for p in (ROOT / 'src').iterdir() if p.is_dir())


def _resolve(token: str, source: Path) -> list[Path] | None:
    """Candidate files for one named path (any existing one will do); None: not a tree path."""
    parts = token.split('/')
    index = next(i for i, seg in enumerate(parts) if seg in PREFIXES)
    lead, rest = parts[:index], parts[index:]
    rel = '/'.join(rest)
    packages = _packages()
    if not lead:
        if rest[0] == 'config':
            own = _package_of(source)
            order = ([own] if own else []) + [p for p in packages if p != own]
            return [ROOT / 'src' / pkg / rel for pkg in order]
        return [ROOT / rel]
    # Installed forms: [install/<pkg>/]share/<pkg>/x -> src/<pkg>/x.
    if len(lead) >= 2 and lead[-2] == 'share' and lead[-1] in packages:
        return [ROOT / 'src' / lead[-1] / rel]
    if lead[-1] in packages and (lead == [lead[-1]] or lead == ['src', lead[-1]]):
        return [ROOT / 'src' / lead[-1] / rel]
    if not (ROOT / lead[0]).exists():
        return None
    return [ROOT / '/'.join(lead) / rel]


def _named_paths() -> list[tuple[Path, str, str | None]]:
    """(naming file, path as named, pytest node name or None) for every path in the tree."""
    found: list[tuple[Path, str, str | None]] = []
    for source in _scanned_files():
        try:
            text = source.read_text(encoding='utf-8')
        except UnicodeDecodeError:
            continue
        for match in TOKEN.finditer(text):
            token = match.group(0)
            if '://' in token or TEMPLATE_CHARS & set(token) or token.startswith('/'):
                continue
            token, _, node = token.partition('::')
            token = token.rstrip('.,:;')
            node = node.rstrip('.,:;)') or None
            segments = token.split('/')
            if len(segments) < 2 or not PREFIXES_SET & set(segments[:-1]):
                continue
            if any(seg in ('', '.', '..') for seg in segments[:-1]):
                continue
            found.append((source, token, node))
    return found


def _missing() -> tuple[int, list[str]]:
    named = _named_paths()
    missing: list[str] = []
    checked = 0
    for source, token, node in named:
        candidates = _resolve(token, source)
        if candidates is None:
            continue
        checked += 1
        where = f'{source.relative_to(ROOT)}: {token}' + (f'::{node}' if node else '')
        existing = [c for c in candidates if c.exists()]
        if not existing:
            missing.append(where)
        elif node and existing[0].is_file():
            name = re.split(r'[\[(]', node)[0]
            if name and name not in existing[0].read_text(encoding='utf-8'):
                missing.append(f'{where} (no {name} in the file)')
    return checked, missing


def test_every_named_path_exists() -> None:
    checked, missing = _missing()
    assert checked >= MIN_PATHS, f'only {checked} paths found: the scan is broken'
    assert not missing, f'{len(missing)} of {checked} named paths do not exist:\n' + '\n'.join(
        missing
    )


@pytest.mark.parametrize(
    ('token', 'source', 'expected'),
    [
        ('docs/model.md', 'README.md', 'docs/model.md'),
        ('config/rig.yaml', 'README.md', 'src/flapwing_rig/config/rig.yaml'),
        (
            'install/flapwing_rig/share/flapwing_rig/config/live.yaml',
            'docs/live.md',
            'src/flapwing_rig/config/live.yaml',
        ),
        (
            'flapwing_sim/config/bench_vehicle.yaml',
            'README.md',
            'src/flapwing_sim/config/bench_vehicle.yaml',
        ),
    ],
)
def test_resolution_rules(token: str, source: str, expected: str) -> None:
    candidates = _resolve(token, ROOT / source)
    assert candidates is not None
    assert ROOT / expected in candidates


def test_a_missing_path_is_reported(tmp_path: Path) -> None:
    # The check can fail: a name that does not exist resolves to no existing candidate.
    candidates = _resolve('docs/no-such-page.md', ROOT / 'README.md')
    assert candidates is not None
    assert not any(c.exists() for c in candidates)
    assert _resolve('stage/tests/unit/rig', ROOT / 'README.md') is None
