"""Provenance of benchmark results: the date, the command and the package-source fingerprint.

Every results file under ``benchmarks/results/`` says when it was written, by which command and
on which package sources (:func:`code_fingerprint`), so that a reader
(and ``benchmarks/results_status.py``) can tell a result of the current sources from an older one.
"""

from __future__ import annotations

import functools
import shlex
import sys
import time
from pathlib import Path

__all__ = ["code_fingerprint", "provenance", "provenance_line", "with_provenance"]


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 (first 12 hex digits) of the package's Python sources, to tie results to code.

    Computed once per process (at the first call, normally right after import), so that
    records of a long run carry the sources the process runs even if files are edited
    meanwhile.
    """
    import hashlib

    import safe_tube_env

    root = Path(safe_tube_env.__file__).parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def provenance() -> str:
    """``"sources <fingerprint>, measured <UTC date and time>"``: the line results files carry."""
    import datetime

    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return f"sources `{code_fingerprint()}`, measured {now}"


def provenance_line(argv: list[str] | None = None) -> str:
    """One Markdown line: the UTC date and time, the command and the package sources.

    Parameters
    ----------
    argv : list of str, optional
        The command (default ``sys.argv``); an absolute script path is shortened to its
        ``benchmarks/...`` part so that no machine path is written.
    """
    args = list(sys.argv if argv is None else argv)
    if args and "benchmarks/" in args[0]:
        args[0] = "benchmarks/" + args[0].rsplit("benchmarks/", 1)[1]
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    cmd = shlex.join(["python", *args]) if args else "python"
    return f"Written on {when} by `{cmd}` on package sources `{code_fingerprint()}`."


def with_provenance(text: str, argv: list[str] | None = None) -> str:
    """``text`` (Markdown) with :func:`provenance_line` after its first line (the title)."""
    head, sep, rest = text.partition("\n")
    return (
        f"{head}\n\n{provenance_line(argv)}\n{sep}{rest}"
        if sep
        else f"{head}\n\n{provenance_line(argv)}\n"
    )
