"""Every `v360-build` / `v360-stage` command the README shows is valid: each runs with --dry-run on
the demo building list (so the README cannot name a stage, option or parameter that does not exist)."""
from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from v360.pipeline.cli import build as cli

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    """The v360-build / v360-stage command lines of the README's code blocks (comments dropped)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    out = []
    for block in re.findall(r"```(?:\w+)?\n(.*?)```", text, re.S):
        for line in block.splitlines():
            for part in line.split("&&"):
                part = part.split("#", 1)[0].strip()
                m = re.match(r"^(?:\S*/)?(v360-(?:build|stage))\b(.*)$", part)
                if m:
                    out.append(f"{m.group(1)}{m.group(2)}")
    return out


def test_readme_shows_both_commands():
    cmds = readme_commands()
    assert any(c.startswith("v360-build") for c in cmds) and any(c.startswith("v360-stage") for c in cmds), cmds


@pytest.mark.parametrize("command", readme_commands())
def test_readme_command_dry_runs_on_the_demo_list(command, tmp_path, capsys, demo_list):
    prog, *args = shlex.split(command)
    # the demo list instead of the README's lists; a store and synthetic cache of our own
    if "--buildings" in args:
        i = args.index("--buildings")
        del args[i:i + 2]
    if "--out" in args:
        i = args.index("--out")
        del args[i:i + 2]
    args = [a for a in args if a not in ("--dry-run", "--status")]
    args = [str(ROOT / a) if prev == "--config" and not Path(a).is_absolute() else a
            for prev, a in zip([""] + args, args)]
    args += ["--buildings", str(demo_list), "--out", str(tmp_path / "360v.zarr"),
             "--data-root", f"synthetic={tmp_path / 'synthetic'}", "--dry-run"]
    main = cli.build_main if prog == "v360-build" else cli.stage_main
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 0, f"{command}: {err}"
    assert not (tmp_path / "360v.zarr").exists()  # a dry run creates no store
