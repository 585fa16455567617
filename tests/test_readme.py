"""The README's shell commands, and those of the docs pages its reference moved to: each one
parses and names files that exist (default), and all of them run in order in a scratch
folder (slow; CI runs the main command itself, as the README's install line). The README's
table of commands names every subcommand.

A fenced `bash` block is executed line by line; `text` blocks (e.g. the multi-host launch,
which needs a cluster, or the hour-long default posterior) are shown, not run.
"""

import os
import re
import shlex
import subprocess
import sys

import pytest

from cvsjax.cli import build_parser

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
PAGES = ("README.md", "docs/cli.md", "docs/posterior.md", "docs/atria_and_valves.md")
"""The README and the docs pages that carry its commands, in the order their commands run."""


def bash_blocks():
    blocks = []
    for page in PAGES:
        text = open(os.path.join(ROOT, page)).read()
        blocks += re.findall(r"```bash\n(.*?)```", text, re.S)
    return blocks


def commands():
    """(line, argv) of every command in a bash block, the CI install/test lines excepted."""
    out = []
    for block in bash_blocks():
        for line in block.strip().splitlines():
            if "pip install" in line or "python -m pytest" in line:
                continue  # what CI runs: install and test commands
            out.append(line)
    return out


README_COMMANDS = commands()


def subcommands():
    return set(build_parser()._subparsers._group_actions[0].choices)


def test_readme_shows_every_subcommand():
    shown = {shlex.split(c)[1] for c in README_COMMANDS if c.startswith("cvsjax ")}
    assert shown == subcommands(), subcommands() ^ shown


def test_readme_table_names_every_subcommand():
    text = open(README).read()
    tabled = set(re.findall(r"^\| \[`([a-z]+)`\]\(docs/cli\.md#\1\) \|", text, re.M))
    assert tabled == subcommands(), subcommands() ^ tabled


@pytest.mark.parametrize("line", README_COMMANDS)
def test_readme_command_parses_and_its_inputs_exist(line):
    argv = shlex.split(line)
    assert argv[0] == "cvsjax", f"README command is not a cvsjax command: {line}"
    args = build_parser().parse_args(argv[1:])  # exits (SystemExit) on an unknown option
    produced = {shlex.split(c)[-1] for c in README_COMMANDS}  # earlier commands' --out
    for key in ("data", "config"):
        paths = getattr(args, key, None)
        for path in [paths] if isinstance(paths, str) else paths or []:
            if path not in produced:
                assert os.path.exists(os.path.join(ROOT, path)), f"{line}: {path} does not exist"


@pytest.mark.slow
def test_readme_commands_run_in_order(tmp_path):
    os.symlink(os.path.join(ROOT, "data"), tmp_path / "data")
    env = dict(os.environ, PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
    for line in README_COMMANDS:
        run = subprocess.run(line, shell=True, cwd=tmp_path, env=env, capture_output=True,
                             text=True, timeout=900)  # fmt: skip
        assert run.returncode == 0, f"{line}\n{run.stderr[-3000:]}"
        out = shlex.split(line)[-1]
        assert os.path.exists(tmp_path / out), f"{line} wrote nothing at {out}"
