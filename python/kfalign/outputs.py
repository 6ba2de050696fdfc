"""Outputs never destroy inputs (docs/user-guide.md, "Outputs and inputs").

Before any work a command checks its outputs:

* an output that is one of its inputs (the same file, by ``os.path.samefile`` or, for a
  file not yet there, the same resolved path) is refused;
* an existing output is replaced only when it is a kfalign output of the same kind
  (constants JSON of ``format: alignment-constants/1``, a geometry file, a folder of
  ``fit`` outputs, a Millepede binary with its labels file); any other existing file is
  refused unless the command is given ``--force``;
* the output's folder must exist and be writable (a test file is created and removed).

Every file is then written atomically (a temporary file in the same folder, then
``os.replace``), so a failure leaves the previous file whole.
"""
from __future__ import annotations

import os
import re
import secrets
from typing import Iterable, Optional

from .errors import InputError

#: the largest --threads accepted: this many per core
THREADS_PER_CORE = 4


def max_threads() -> int:
    return THREADS_PER_CORE * (os.cpu_count() or 1)


def check_threads(threads, what: str = "threads") -> Optional[int]:
    """None (all cores) or an integer 1..THREADS_PER_CORE x the cores; 0 means all cores
    (the core's convention). Anything else is an InputError."""
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, int):
        try:
            import numpy as np

            if isinstance(threads, np.integer):
                threads = int(threads)
            else:
                raise TypeError
        except TypeError:
            raise InputError(f"{what} must be an integer, got {threads!r}") from None
    if threads == 0:
        return 0
    cap = max_threads()
    if not 1 <= threads <= cap:
        raise InputError(f"{what} must be between 1 and {cap} ({THREADS_PER_CORE} per core on this machine's "
                         f"{os.cpu_count() or 1}), got {threads}")
    return threads


def threads_arg(text: str) -> int:
    """argparse type of --threads: 1..THREADS_PER_CORE x the cores."""
    import argparse

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    cap = max_threads()
    if not 1 <= n <= cap:
        raise argparse.ArgumentTypeError(f"must be between 1 and {cap} ({THREADS_PER_CORE} per core), got {n}")
    return n


def same_file(a, b) -> bool:
    """Whether two paths name the same file (hard links and symlinks included)."""
    a, b = os.fspath(a), os.fspath(b)
    try:
        if os.path.exists(a) and os.path.exists(b):
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(os.path.abspath(a)) == os.path.realpath(os.path.abspath(b))


def _input_paths(inputs) -> list:
    out = []
    for role, p in inputs:
        if p is None:
            continue
        if isinstance(p, (list, tuple)):
            out.extend((role, q) for q in p if q is not None)
        else:
            out.append((role, p))
    # a ROOT path FILE.root:TREE names FILE.root
    res = []
    for role, p in out:
        s = os.fspath(p)
        if ".root:" in s.lower() and not os.path.exists(s):
            s = s[: s.lower().rindex(".root:") + 5]
        res.append((role, s))
    return res


def refuse_inputs(output: str, role: str, inputs: Iterable) -> None:
    for irole, ip in _input_paths(inputs):
        if same_file(output, ip):
            raise InputError(f"{role} {output} is the same file as {irole} {ip}: an output never replaces an input; "
                             f"give another {role}")


def check_dir_writable(path: str, role: str) -> None:
    """The folder that will hold ``path`` exists and a file can be created in it."""
    d = os.path.dirname(os.path.abspath(os.fspath(path)))
    if not os.path.isdir(d):
        raise InputError(f"{role} {path}: the folder {d} does not exist (create it first)")
    probe = os.path.join(d, f".kfalign-probe-{secrets.token_hex(6)}")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as e:
        raise InputError(f"{role} {path}: cannot write in {d}: {e.strerror or e}") from None
    os.close(fd)
    try:
        os.unlink(probe)
    except OSError:
        pass


_FORMAT_RE = re.compile(rb'^\s*\{\s*"format"\s*:\s*"alignment-constants/1"')


def _is_constants(path: str) -> bool:
    """kfalign writes the format key first: its files are recognised from their first bytes
    (a covariance may make them gigabytes); other files are parsed if they are small."""
    import json

    try:
        with open(path, "rb") as f:
            head = f.read(4096)
            if _FORMAT_RE.match(head):
                return True
            if os.path.getsize(path) > (64 << 20):
                return False
            f.seek(0)
            doc = json.loads(f.read().decode("utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(doc, dict) and doc.get("format") == "alignment-constants/1"


def _is_geometry(path: str) -> bool:
    try:
        from .io import read_geometry

        read_geometry(path)
        return True
    except Exception:  # anything that is not a readable geometry is "not of the kind"
        return False


def _is_mille(path: str) -> bool:
    from .mille import _sidecars

    labels = _sidecars(os.path.splitext(path)[0])["labels"]
    return os.path.exists(labels)


def _is_fit_dir(path: str) -> bool:
    return os.path.isdir(path) and all(n in ("tracks.parquet", "residuals.parquet") or n.startswith(".")
                                       for n in os.listdir(path))


_KINDS = {"constants": (_is_constants, "alignment constants (format alignment-constants/1)"),
          "geometry": (_is_geometry, "a geometry file"),
          "mille": (_is_mille, "a Millepede binary written by kfalign mille (with its .labels.json)"),
          "fit": (_is_fit_dir, "a folder of kfalign fit outputs (tracks.parquet, residuals.parquet)")}


def check_output(path, role: str, kind: str, inputs=(), force: bool = False) -> None:
    """All the checks above for one output ``path`` (``kind``: constants, geometry, mille, fit)."""
    if path is None:
        return
    path = os.fspath(path)
    refuse_inputs(path, role, inputs)
    if kind == "fit":
        if os.path.exists(path) and not os.path.isdir(path):
            raise InputError(f"{role} {path}: exists and is not a folder (fit writes a folder of Parquet files)")
        if os.path.isdir(path):
            for n in ("tracks.parquet", "residuals.parquet"):
                refuse_inputs(os.path.join(path, n), role, inputs)
            if not force and not _is_fit_dir(path):
                raise InputError(f"{role} {path}: the folder holds other files than kfalign fit outputs; "
                                 "give an empty or new folder, or --force")
            check_dir_writable(os.path.join(path, "tracks.parquet"), role)
        else:
            check_dir_writable(path, role)
        return
    if os.path.isdir(path):
        raise InputError(f"{role} {path}: is a folder, not a file")
    check_dir_writable(path, role)
    if os.path.exists(path) and not force:
        test, what = _KINDS[kind]
        if not test(path):
            raise InputError(f"{role} {path}: exists and is not {what}; kfalign replaces only its own outputs: "
                             "give another path, or --force to replace it")
