"""README.md's Python block runs as written (pointed at the test daemon's service)."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def python_blocks(markdown: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", markdown, flags=re.S)


def test_the_readme_python_block_runs(daemon, capsys):
    blocks = python_blocks((REPO / "README.md").read_text())
    assert len(blocks) == 1, f"{len(blocks)} python blocks in README.md"
    code = blocks[0]
    assert '"didsee/depth"' in code
    exec(compile(code.replace('"didsee/depth"', repr(daemon.service)), "README.md", "exec"), {})
    out = capsys.readouterr().out
    # The fill backend keeps the sensor's 0.8 m and fills the hole around it.
    assert out.startswith("(480, 640) 0.8"), out


def test_gitignore_covers_what_the_documented_commands_leave():
    import subprocess

    # `pip install ./python` leaves python/build/ and python/didsee_client.egg-info/; pytest
    # leaves .pytest_cache/.
    paths = ["python/build/lib/x.py", "python/didsee_client.egg-info/PKG-INFO", "python/.pytest_cache/v"]
    got = subprocess.run(
        ["git", "check-ignore", "--no-index", *paths], cwd=REPO, capture_output=True, text=True
    )
    assert sorted(got.stdout.split()) == sorted(paths), got.stdout + got.stderr
