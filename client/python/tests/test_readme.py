"""The Python snippets of the READMEs (the package's and the repository's)
run as written (against the test server instead of 127.0.0.1:50051)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from conftest import ServerProcess

HERE = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.MULTILINE | re.DOTALL)


@pytest.mark.parametrize("readme", ["README.md", "README_SECTION.md", "../../README.md"])
def test_readme_snippets_run(
    readme: str, server: ServerProcess, capsys: pytest.CaptureFixture[str]
) -> None:
    blocks = BLOCK.findall((HERE / readme).read_text())
    assert blocks, f"no python blocks in {readme}"
    namespace: dict[str, object] = {}
    for block in blocks:
        code = block.replace("127.0.0.1:50051", server.address)
        exec(compile(code, readme, "exec"), namespace)  # noqa: S102 - our own docs
    out = capsys.readouterr().out
    if readme.endswith("README.md"):
        # The ten lines reach the goal.
        first = out.splitlines()[0].split()
        assert first[:2] == ["reached:", "True"] and float(first[3]) <= 0.05, out
    if readme == "README.md":
        # The package README's error example names the field.
        assert "config.mpc.horizon" in out
