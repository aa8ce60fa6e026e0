"""The installed ``peract`` command (``[project.scripts]``). CPU training is much faster with
tcmalloc than with glibc's malloc (the 3D convs otherwise spend long in page faults;
``bench/train_step.py`` measures it), and a preload only works from the process start: so when
the library is on the machine (Debian/Ubuntu: ``apt-get install libtcmalloc-minimal4``) and not
yet preloaded, ``peract`` re-executes itself once with ``LD_PRELOAD`` set to it, before importing
anything heavy. ``PERACT_TCMALLOC=0`` turns this off; ``PERACT_TCMALLOC=/path/libtcmalloc.so``
names another library. ``python -m peract_cli.main`` never re-executes (set ``LD_PRELOAD``
yourself, as the Makefile does)."""
from __future__ import annotations

import glob
import os
import sys
from typing import Callable, Mapping

TCMALLOC_GLOB = "/usr/lib/*-linux-gnu/libtcmalloc_minimal.so.4"
SWITCH = "PERACT_TCMALLOC"
_TRIED = "_PERACT_TCMALLOC_TRIED"


def find_tcmalloc(environ: Mapping[str, str] | None = None) -> str | None:
    """The tcmalloc library to preload: ``$PERACT_TCMALLOC`` when it names a file, else the
    system's ``libtcmalloc_minimal.so.4``, else None."""
    named = (os.environ if environ is None else environ).get(SWITCH, "")
    if named not in ("", "0", "1") and os.path.isfile(named):
        return named
    found = sorted(glob.glob(TCMALLOC_GLOB))
    return found[0] if found else None


def tcmalloc_environ(environ: Mapping[str, str]) -> dict | None:
    """The environment to re-execute ``peract`` with, or None to go on as it is (switched off,
    already preloaded, tried once, or no tcmalloc on this machine)."""
    preload = environ.get("LD_PRELOAD", "")
    if environ.get(SWITCH) == "0" or environ.get(_TRIED) or "tcmalloc" in preload:
        return None
    lib = find_tcmalloc(environ)
    if lib is None:
        return None
    return {**environ, "LD_PRELOAD": f"{lib}:{preload}" if preload else lib, _TRIED: "1"}


def reexec_with_tcmalloc(argv: list[str] | None = None, environ: Mapping[str, str] | None = None,
                         execve: Callable = os.execve) -> None:
    """Replace this process by the same command with tcmalloc preloaded (see the module
    docstring); returns only when it does not (nothing to do, or the exec failed)."""
    env = tcmalloc_environ(os.environ if environ is None else environ)
    if env is None:
        return
    argv = list(sys.argv if argv is None else argv)
    try:
        execve(sys.executable, [sys.executable, *argv], env)
    except OSError:  # pragma: no cover - go on without tcmalloc
        return


def main() -> None:  # pragma: no cover - the console script
    reexec_with_tcmalloc()
    from peract_cli.main import cli  # noqa: PLC0415 - after the re-exec: torch must load with tcmalloc

    cli(prog_name="peract")


if __name__ == "__main__":  # pragma: no cover
    main()
