"""The user docs: every relative link and path they cite resolves, each measured run is
complete and small, and the README and user docs carry no work history, in their text or
file names."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RESULTS = DOCS / "results"
MARKDOWN = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]

# Pages that a branch being merged alongside this one adds; remove a name once its page
# is on main.
PAGES_FROM_OTHER_BRANCHES: set[str] = set()

LINK = re.compile(r"\]\(([^)\s]+)\)")
CODE_SPAN = re.compile(r"`([^`\s]+)`")
# A code span that names a file or folder of the repository (not a command, a glob, a
# placeholder or a path inside a run's own output directory).
REPO_PATH = re.compile(r"^(docs|src|tests|tools)/[\w./-]*(/|\.(md|py|yaml|json|png|txt|sh|toml))$")


def relative_links(path: Path) -> list[str]:
    """Markdown link targets of `path` that point inside the repository."""
    links = LINK.findall(path.read_text())
    return [link for link in links if not re.match(r"^[a-z]+:|^#", link)]


def repo_paths(path: Path) -> list[str]:
    """Repository paths that `path` names in code spans (e.g. `docs/results/X/`)."""
    return [span for span in CODE_SPAN.findall(path.read_text()) if REPO_PATH.match(span)]


def exists(target: Path) -> bool:
    return target.exists() or target.relative_to(ROOT).as_posix() in PAGES_FROM_OTHER_BRANCHES


@pytest.mark.parametrize("page", MARKDOWN, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(page: Path) -> None:
    broken = [
        link
        for link in relative_links(page)
        if not exists((page.parent / link.split("#")[0]).resolve())
    ]
    assert not broken, f"{page.relative_to(ROOT)}: links to nothing: {broken}"


@pytest.mark.parametrize("page", MARKDOWN, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_cited_repository_path_exists(page: Path) -> None:
    missing = [span for span in repo_paths(page) if not exists(ROOT / span.rstrip("/"))]
    assert not missing, f"{page.relative_to(ROOT)}: names missing paths: {missing}"


def test_readme_index_lists_every_docs_page() -> None:
    readme = (ROOT / "README.md").read_text()
    unlisted = [p.name for p in sorted(DOCS.glob("*.md")) if f"docs/{p.name}" not in readme]
    assert not unlisted, f"README.md: the docs index lacks {unlisted}"


def test_readme_links_nothing_outside_the_repository() -> None:
    outside = [
        link
        for link in relative_links(ROOT / "README.md")
        if ROOT not in (ROOT / link).resolve().parents
    ]
    assert not outside and "../shared" not in (ROOT / "README.md").read_text()


# Work-history labels: numbered sessions ("session 12", session_3, session8, Session-2),
# "this session", "another helper's", numbered runs ("run 2", run2.json; not "run 3/30").
# A `git show SHA:PATH` names a path as it was in history, so it may keep its old name.
HISTORY = re.compile(
    r"\bsessions?[\s_-]*[0-9]|(this|that) session|another helper|helper's"
    r"|(?-i:\brun[\s_-]?[0-9]\b(?!/))",
    re.IGNORECASE,
)
GIT_SHOW = re.compile(r"git show [0-9a-f]{7,40}:\S+")
# Cited by docs/demonstrations.md, which another branch is rewriting: rename it there.
RENAMED_ELSEWHERE = (
    "docs/results/2026-12-13-microhookact-failure-diagnosis/diagnostics/creep_onset_session8.txt"
)


def test_no_work_history_outside_the_research_log() -> None:
    pages = [ROOT / "README.md", *sorted(DOCS.rglob("*"))]
    hits = [
        p.relative_to(ROOT).as_posix()
        for p in set(pages)
        if p.is_file()
        and p.name != "research.md"
        and p.suffix in {".md", ".json", ".txt"}
        and HISTORY.search(GIT_SHOW.sub("", p.read_text()).replace(RENAMED_ELSEWHERE, ""))
    ]
    assert not hits, f"work history outside docs/research.md: {sorted(hits)}"


def test_no_work_history_in_file_names() -> None:
    named = [
        path
        for p in DOCS.rglob("*")
        if HISTORY.search(p.name.replace("_", " "))
        and (path := p.relative_to(ROOT).as_posix()) != RENAMED_ELSEWHERE
    ]
    assert not named, f"work-history labels in file names: {sorted(named)}"


RUNS = sorted(p for p in RESULTS.iterdir() if p.is_dir())


@pytest.mark.parametrize("run", RUNS, ids=lambda p: p.name)
def test_each_run_is_a_complete_small_summary(run: Path) -> None:
    if run.name != "latest":
        assert re.fullmatch(r"\d{4}-\d{2}-\d{2}-[a-z0-9-]+", run.name), (
            f"{run}: expected a name YYYY-MM-DD-what-it-measures"
        )
    for name in ("README.md", "report.md", "summary.json"):
        assert (run / name).is_file(), f"{run}: missing {name}"
    files = [p for p in run.rglob("*") if p.is_file()]
    size = sum(p.stat().st_size for p in files)
    assert size < 1_000_000, f"{run}: {size} bytes, expected under 1 MB"
    kinds = {p.suffix for p in files}
    assert kinds <= {".md", ".json", ".txt", ".png", ".done"}, f"{run}: keeps {kinds}"
    for p in files:
        if p.suffix != ".png":
            text = p.read_text()
            assert not re.search(r"(^|[\s\"'`(])/(work|tmp|home)/", text), (
                f"{p}: names a machine path"
            )


def test_docs_stay_under_5_mb() -> None:
    size = sum(p.stat().st_size for p in DOCS.rglob("*") if p.is_file())
    assert size < 5_000_000, f"docs/: {size} bytes, expected under 5 MB"
