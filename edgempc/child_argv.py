"""The one builder of `edgempc` command lines for child processes and manifests.

Options are named as argparse names them (`signing_key` is `--signing-key`), so a caller writes
`command_line("edge", connect=..., settings=...)`; tests parse what it builds with the real
parser, so a flag that does not exist fails there, not in a pod.
"""

from __future__ import annotations

import sys
from pathlib import Path

PYTHON_CLI = (sys.executable, "-m", "edgempc.cli")


def command_line(command: str, **options: object) -> list[str]:
    """[command, --flag, value, ...] in the order given: None is left out, True is a bare
    switch (False left out), a list or tuple repeats the flag once per item."""
    argv = [command]
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            argv.append(flag)
        elif isinstance(value, list | tuple):
            for item in value:
                argv += [flag, str(item)]
        else:
            argv += [flag, str(value)]
    return argv


def child_process(command: str, **options: object) -> list[str]:
    """The argv that runs `edgempc COMMAND ...` with this interpreter (as fly's children)."""
    return [*PYTHON_CLI, *command_line(command, **options)]


def settings_child(
    command: str,
    settings_file: Path,
    connect: str,
    out: Path,
    cpu: int | None = None,
    priority: str | None = None,
) -> list[str]:
    """A child that flies what the parent resolved: the settings by file, where to talk, where
    to log and (if given) which CPU to run on and at what priority, by flag."""
    return child_process(
        command, settings=settings_file, connect=connect, out=out, cpu=cpu, priority=priority
    )
