"""The documentation's code runs as written: every ```python block of README.md and docs/*.md, in
order, one namespace per file (a later block may use an earlier block's names); a `print(...)  # x`
line must print x."""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_the_docs_have_code_to_run():
    assert python_blocks((ROOT / "README.md").read_text()), "README.md has no python block"


@pytest.mark.slow
@pytest.mark.timeout(900)  # a few compiles of the shipped models and the suite on two CPU cores
@pytest.mark.parametrize("doc", [d for d in DOCS if python_blocks(d.read_text())], ids=lambda d: d.name)
def test_every_python_block_runs(doc, monkeypatch, tmp_path, capsys):
    monkeypatch.chdir(tmp_path)  # blocks that write files write them here
    namespace: dict = {"__name__": "__doc__"}
    for i, block in enumerate(python_blocks(doc.read_text())):
        try:
            exec(compile(block, f"{doc.name}[block {i}]", "exec"), namespace)
        except Exception as e:  # name the block that broke
            raise AssertionError(f"{doc.name}, python block {i} fails: {type(e).__name__}: {e}\n{block}") from e
        printed = capsys.readouterr().out
        for want in re.findall(r"^\s*print\(.*\)\s+#\s*(.+?)\s*$", block, flags=re.M):
            assert want in printed, f"{doc.name}, python block {i}: printed {printed!r}, the comment says {want!r}"
