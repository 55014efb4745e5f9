"""The README's Python API example runs as printed (small settings, a fresh directory)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_api_example() -> str:
    section = README.read_text().split("## Python API", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the Python API section holds one example"
    return blocks[0]


def test_the_python_api_example_runs(tmp_path, monkeypatch, capsys):
    code = python_api_example()
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, "README.md:python-api", "exec"), namespace)
    out = capsys.readouterr().out
    assert re.search(r"test accuracy \d\.\d{3}, best epoch \d", out)
    assert re.search(r"^ConViTac \S+$", out, flags=re.M)  # the model class, a predicted name
    assert "| cec | 2 |" in out  # the study's table
    assert (tmp_path / "runs" / "api-study" / "results.md").is_file()
    assert (tmp_path / "runs" / "api-tables" / "table_5.md").is_file()
    # every name the example binds is used by a later line of it
    for name in re.findall(r"^(\w+) = ", code, flags=re.M):
        uses = re.findall(rf"\b{name}\b", code)
        assert len(uses) >= 2, f"README example binds {name!r} and never uses it"


def test_the_readme_is_a_front_page_with_its_findings_in_one_table():
    """Under 300 lines; "What we found" at most 40 lines, one table whose rows name a claim, a
    world, a verdict and a report link (the numbers and commands live in the reports)."""
    text = README.read_text()
    assert len(text.splitlines()) < 300
    section = text.split("## What we found", 1)[1].split("\n## ", 1)[0]
    assert len(section.strip().splitlines()) <= 40
    tables = re.findall(r"(?:^\|.*\|\n)+", section, flags=re.M)
    assert len(tables) == 1, "one findings table"
    header, _, *rows = tables[0].splitlines()
    assert [c.strip() for c in header.strip("|").split("|")] == [
        "the paper's claim", "world", "our result", "verdict", "report"
    ]  # fmt: skip
    claims = {c for c in "abcdef" if any(f"| ({c})" in r for r in rows)}
    assert claims == set("abcdef"), f"claims without a row: {set('abcdef') - claims}"
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert len(cells) == 5 and all(cells[1:]), row
        link = re.search(r"\]\((docs/[^)#]+)", cells[4])
        assert link and (README.parent / link.group(1)).is_file(), row
