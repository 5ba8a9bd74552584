"""The product's docs: generated benchmark pages match the results, the README stays a short guide, no product file
cites work history (issue numbers, commit hashes), and every relative link of the docs leads to a file."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 160
CODE_FOLDERS = ("spore_core", "msg_bridge", "spore_ros", "bench", "launch")
HISTORY = [
    re.compile(r"\bissues? ?#?\d+\b", re.IGNORECASE),  # "issue 14", "issues 11-13", "issue #3"
    re.compile(r"\bcommit [0-9a-f]{7,40}\b", re.IGNORECASE),
    re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b"),  # a bare abbreviated commit hash
]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def repository_files() -> list[Path]:
    """The repository's files, tracked or not ignored (what git would ship), relative to it."""
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    return sorted(Path(f) for f in set(listed) if (ROOT / f).is_file())


def product_texts(files: list[Path]) -> list[Path]:
    """README.md, docs/*.md, the Python files of the product's packages, bench/ and launch/, and config/."""
    docs = [f for f in files if f == Path("README.md") or (f.parent == Path("docs") and f.suffix == ".md")]
    code = [f for f in files if f.parts[0] in CODE_FOLDERS and f.suffix == ".py"]
    return docs + code + [f for f in files if f.parts[0] == "config"]


def product_names(files: list[Path]) -> list[str]:
    """Every file and folder name of the repository, relative to it."""
    return sorted({str(f) for f in files} | {str(d) for f in files for d in f.parents if d != Path(".")})


def history_hits(text: str) -> list[str]:
    return [m.group(0) for pattern in HISTORY for m in pattern.finditer(text)]


def test_benchmark_docs_match_the_results() -> None:
    run = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "report.py"), "--check"], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0, run.stderr


def test_readme_is_short() -> None:
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"


def test_history_patterns_find_what_they_must() -> None:
    assert history_hits("fixed in issue 14, see commit 3d6f3d7 and acb6c08") == [
        "issue 14",
        "commit 3d6f3d7",
        "3d6f3d7",
        "acb6c08",
    ]
    assert history_hits("seed 2022, 1e-7 grid, 640 x 480, max_pixels 2304000, facade") == []


def test_no_product_file_cites_work_history() -> None:
    files, hits = repository_files(), []
    for path in product_texts(files):
        for n, line in enumerate((ROOT / path).read_text(errors="replace").splitlines(), 1):
            hits += [f"{path}:{n}: {hit}" for hit in history_hits(line)]
    hits += [
        f"file name {name}" for name in product_names(files) if history_hits(re.sub(r"[_.-]", " ", Path(name).name))
    ]
    assert not hits, "work history in the product:\n" + "\n".join(hits)


def test_relative_links_lead_to_files() -> None:
    broken = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in LINK.findall(doc.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a URL or an anchor of the same page
            if not (doc.parent / target.split("#")[0]).exists():
                broken.append(f"{doc.relative_to(ROOT)}: {target}")
    assert not broken, "links to missing files:\n" + "\n".join(broken)


def test_a_written_result_records_its_command_machine_and_date(tmp_path: Path) -> None:
    from bench.results_io import recorded, write_result

    run: dict = {"backends": {}}
    data = {"runs": {"default": run}}
    argv = ["--backends", "spore", "--note", "a b"]
    write_result(tmp_path / "r.json", data, ROOT / "bench" / "latency.py", argv, record=run)
    written = json.loads((tmp_path / "r.json").read_text())
    assert recorded(written, "command") == ["python bench/latency.py --backends spore --note 'a b'"]
    assert re.fullmatch(r".+ \(\d+ cores\)(, torch \d+ threads)?", written["runs"]["default"]["machine"])
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", written["runs"]["default"]["date"])
    assert "command" not in written  # the run's, not the file's
