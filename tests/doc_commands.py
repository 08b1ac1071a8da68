"""The shell commands of a tutorial page, as tests/test_docs.py runs them.

Every command of a page's ``bash`` blocks is a ``qlearn ...`` line; the test runs each in
its own process's stead, in the test's one (``qlearn.cli.main``, so that JAX starts once
and the pages' programs compile once), in the page's working folder. The commands run as
short runs, as the tutorial's index says: the counts a command gives (``--total-steps``,
``--steps``, ``--episodes``, ``--seeds``) are lowered to at most CLI_CAPS, and a command
that trains but names no budget gets one (APPENDED). ``--no-progress`` hides the bars. A
block the test should not run is preceded by ``<!-- not run: REASON -->``.
"""

from __future__ import annotations

import shlex

# flag -> the most a tutorial command may ask for when the tests run it
CLI_CAPS = {"--total-steps": 2_000, "--steps": 2_000, "--episodes": 40, "--seeds": 2}
# command -> what it gets when it names none of it: a short budget
APPENDED = {"train": {"--total-steps": "2000"}, "compare": {"--total-steps": "2000"},
            "demo": {"--seeds": "2"}}
QUIET = ("train", "compare", "demo", "sweep")


def commands(source: str) -> list[list[str]]:
    """The argv of every command of a shell block (continued lines joined, comments cut)."""
    found = []
    for line in source.replace("\\\n", " ").splitlines():
        argv = shlex.split(line, comments=True)
        if argv:
            found.append(argv)
    return found


def shorten(argv: list[str]) -> list[str]:
    """``argv`` as the test runs it: counts lowered to CLI_CAPS, a budget appended."""
    argv = list(argv)
    for i, arg in enumerate(argv):
        flag, equals, value = arg.partition("=")
        if flag not in CLI_CAPS:
            continue
        if equals and value.isdigit():
            argv[i] = f"{flag}={min(int(value), CLI_CAPS[flag])}"
        elif not equals and i + 1 < len(argv) and argv[i + 1].replace("_", "").isdigit():
            argv[i + 1] = str(min(int(argv[i + 1].replace("_", "")), CLI_CAPS[flag]))
    command = argv[1] if len(argv) > 1 else ""
    if "--help" in argv or "-h" in argv:
        return argv
    given = {arg.partition("=")[0] for arg in argv}
    for flag, value in APPENDED.get(command, {}).items():
        if flag not in given:
            argv += [flag, value]
    if command in QUIET and "--no-progress" not in given:
        argv.append("--no-progress")
    return argv


def run(argv: list[str], shorten_counts: bool = True) -> None:
    """Run one command in this process; raise if it is not qlearn's or exits non-zero."""
    if argv[0] != "qlearn":
        raise ValueError(f"the docs test runs only qlearn commands, not `{shlex.join(argv)}`;"
                         " precede the block with <!-- not run: REASON -->")
    from qlearn.cli import main

    argv = shorten(argv) if shorten_counts else argv
    try:
        code = main(argv[1:])
    except SystemExit as stop:  # argparse: --help, or a usage error
        code = stop.code
    if code not in (0, None):
        raise RuntimeError(f"`{shlex.join(argv)}` exited with status {code}")
