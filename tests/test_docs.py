"""The documentation runs as written (issue 12, item 1).

Every fenced block of README.md and docs/*.md (whatever files are there) is extracted
and, by its language:

- ``sh`` / ``bash``: run with bash (``set -eo pipefail``), the blocks of one document in
  order, in one fresh folder per document; ``kfalign`` and ``python`` on the PATH are this
  interpreter's;
- ``python``: run with this interpreter, in the same folder;
- ``yaml`` / ``json``: parsed; with ``<!-- file: NAME -->`` on the line before the fence
  the block is written to NAME in the folder first, for the commands after it; a YAML
  block with ``modules`` is read as a geometry, one with only align-config keys is
  validated as an align config;
- ``text`` (and ``math``, ``latex`` for formulas): not run (output listings, command
  synopses, schemas with ellipses);
- ``<!-- doc-test: not-run: REASON -->`` before a fence: not run; the reason is required
  (used for ``pip install .``, a 7-minute build that CI does through ``make``).

A block in any other language, or without one, fails the test: mark it.

Reduced size, not skipped: ``--tracks N`` in commands and the track count of
``simulate_tracks(geo, N, ...)`` are capped at KFALIGN_DOC_TRACKS (default 2000).
``make TARGET`` inside a block: ``make demo`` runs the demo's recipe
(``python -m kfalign.demo``) at that size; other targets are checked with ``make -n``
(they exist; ``make test`` is what CI itself runs, the benchmarks are figures, not tests).
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CAP = int(os.environ.get("KFALIGN_DOC_TRACKS", "2000"))
RUN_LANGS = {"sh", "bash", "python"}
PARSE_LANGS = {"yaml", "json"}
QUIET_LANGS = {"text", "math", "latex"}

FENCE = re.compile(r"^(\s*)```(\S*)\s*$")
FILE_MARK = re.compile(r"<!--\s*file:\s*(\S+)\s*-->")
NOT_RUN = re.compile(r"<!--\s*doc-test:\s*not-run:\s*(.*?)\s*-->")


def documents() -> list:
    return [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))


def blocks(path: Path) -> list:
    """[(line, lang, text, file name or None, not-run reason or None)] of a Markdown file."""
    lines = path.read_text(encoding="utf-8").splitlines()
    out = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang = m.group(1), m.group(2)
        j = i + 1
        while j < len(lines) and not re.match(rf"^{re.escape(indent)}```\s*$", lines[j]):
            j += 1
        body = "\n".join(x[len(indent):] if x.startswith(indent) else x for x in lines[i + 1:j]) + "\n"
        prev = lines[i - 1] if i else ""
        fm, nr = FILE_MARK.search(prev), NOT_RUN.search(prev)
        out.append((i + 1, lang, body, fm.group(1) if fm else None, nr.group(1) if nr else None))
        i = j + 1
    return out


def reduce_tracks(text: str) -> str:
    text = re.sub(r"--tracks(\s+|=)(\d+)", lambda m: f"--tracks{m.group(1)}{min(int(m.group(2)), CAP)}", text)
    return re.sub(r"(simulate_tracks\(\s*\w+\s*,\s*)(\d+)", lambda m: f"{m.group(1)}{min(int(m.group(2)), CAP)}", text)


def shims(folder: Path) -> Path:
    """A bin folder with kfalign, python and make as the doc test runs them."""
    b = folder / ".doc-bin"
    b.mkdir(exist_ok=True)
    py = sys.executable
    import shutil

    real_make = shutil.which("make") or "make"
    (b / "kfalign").write_text(f'#!/bin/sh\nexec "{py}" -m kfalign "$@"\n')
    (b / "python").write_text(f'#!/bin/sh\nexec "{py}" "$@"\n')
    (b / "make").write_text(
        "#!/bin/sh\n"
        "# make TARGET as the doc test runs it (tests/test_docs.py)\n"
        'if [ "$1" = demo ]; then\n'
        f'  exec "{py}" -m kfalign.demo --out demo-out --tracks {CAP} --report-tracks {CAP}\n'
        "fi\n"
        f'exec "{real_make}" -n -C "{ROOT}" "$@" > /dev/null\n')
    for f in b.iterdir():
        f.chmod(0o755)
    return b


def check_yaml(path_or_text, name, where):
    from kfalign.align import AlignConfig
    from kfalign.io import read_geometry

    doc = yaml.safe_load(path_or_text)
    if isinstance(doc, dict) and "modules" in doc:
        if name:
            read_geometry(name)
        else:
            import tempfile

            with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
                f.write(path_or_text)
            try:
                read_geometry(f.name)
            finally:
                os.remove(f.name)
    elif isinstance(doc, dict) and set(doc) <= set(AlignConfig.KEYS):
        AlignConfig.from_dict(doc, where)


DOCS = documents()


@pytest.mark.parametrize("doc", DOCS, ids=[str(p.relative_to(ROOT)) for p in DOCS])
def test_document_blocks_run_as_written(doc, tmp_path):
    env = dict(os.environ)
    env["PATH"] = f"{shims(tmp_path)}{os.pathsep}{env.get('PATH', '')}"
    src = str(ROOT / "python")
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["MPLBACKEND"] = "Agg"
    # the commands are written for the repository root: its example files and CI helpers
    for name in ("examples", ".ci"):
        (tmp_path / name).symlink_to(ROOT / name, target_is_directory=True)
    rel = doc.relative_to(ROOT)
    for line, lang, text, fname, not_run in blocks(doc):
        where = f"{rel}:{line} ({lang or 'no language'})"
        if not_run is not None:
            assert not_run.strip(), f"{where}: a not-run block needs a reason"
            continue
        if lang in QUIET_LANGS:
            continue
        assert lang in RUN_LANGS | PARSE_LANGS, (
            f"{where}: unmarked block; use sh, bash, python, yaml, json, or text (math) for what is not "
            f"run (the conventions: tests/test_docs.py)")
        if lang in PARSE_LANGS:
            if fname:
                (tmp_path / fname).write_text(text)
            if lang == "json":
                import json

                json.loads(text)
            else:
                cwd = os.getcwd()
                os.chdir(tmp_path)
                try:
                    check_yaml(text, fname, where)
                finally:
                    os.chdir(cwd)
            continue
        code = reduce_tracks(text)
        if lang == "python":
            script = tmp_path / f"_block{line}.py"
            script.write_text(code)
            cmd = [sys.executable, str(script)]
        else:
            cmd = ["bash", "-c", "set -eo pipefail\n" + code]
        p = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, (f"{where} failed (exit {p.returncode}):\n--- block ---\n{code}"
                                   f"--- stdout ---\n{p.stdout[-3000:]}\n--- stderr ---\n{p.stderr[-3000:]}")
