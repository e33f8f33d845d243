"""The repository stands on its own: every reference to its docs resolves, and none points outside it."""

from __future__ import annotations

import importlib
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE = (re.compile(r"\bSPEC\b"), re.compile(r"\.\./\.\./shared|shared/paper|shared/SPEC"))


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / n for n in names if n.endswith((".py", ".md", ".yaml", ".txt", ".toml", ".cfg")) or "/" not in n]


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    kept = "".join(ch for ch in heading.strip().lower() if ch.isalnum() or ch in " -_")
    return kept.replace(" ", "-")


def anchors(doc: Path) -> set[str]:
    return {slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", doc.read_text(), flags=re.M)}


def test_no_reference_to_a_document_outside_the_repository() -> None:
    this = Path(__file__).resolve()
    for path in tracked_text_files():
        if path.resolve() == this or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        for pattern in OUTSIDE:
            match = pattern.search(text)
            assert match is None, f"{path.relative_to(ROOT)}: '{match.group(0)}' refers outside the repository"


DOCS = ROOT / "docs"
# a Markdown page and an anchor: from the repository root (docs/...), relative to the page (../...), or to docs/
PAGE_REF = re.compile(r"(?<![\w/.\-])((?:\.\./)*(?:[\w\-]+/)*[\w\-]+\.md)#([\w\-.%ζ]+)")


def doc_pages() -> list[Path]:
    """Every Markdown page under docs/, sub-folders (docs/results/) included."""
    return sorted(DOCS.rglob("*.md"))


def referenced_page(ref: str, source: Path) -> Path:
    """The file a page reference names: from the repository root (``docs/...``), relative to the page that holds it
    (a Markdown link in docs/), else a page of docs/ (a bare page name in a docstring) or a file at the root."""
    if ref.startswith("docs/"):
        return (ROOT / ref).resolve()
    if source.suffix == ".md" and DOCS in source.parents:
        return (source.parent / ref).resolve()
    return (DOCS / ref).resolve() if (DOCS / ref).is_file() else (ROOT / ref).resolve()


def test_every_docs_anchor_resolves() -> None:
    docs = {page.resolve(): anchors(page) for page in doc_pages()}
    this = Path(__file__).resolve()
    checked = 0
    for path in tracked_text_files():
        if path.resolve() == this or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        for ref, anchor in PAGE_REF.findall(text):
            page = referenced_page(ref, path)
            where = f"{path.relative_to(ROOT)}: {ref}#{anchor}"
            assert page.is_file() or DOCS in page.parents, f"{where}: no such file"
            if DOCS not in page.parents:
                continue  # a file outside docs/, such as the changelog
            assert page in docs, f"{where}: {page.relative_to(ROOT)} is not a page of docs/"
            assert anchor.rstrip(".") in docs[page], f"{where} is not a heading of {page.relative_to(ROOT)}"
            checked += 1
        if path.resolve() in docs:
            for anchor in re.findall(r"\]\(#([^)]+)\)", text):
                assert anchor in docs[path.resolve()], f"{path.relative_to(ROOT)}: #{anchor} is not a heading"
                checked += 1
    assert checked > 40


def _resolves(dotted: str) -> bool:
    """Whether ``laenet.a.b.c`` names a module, or an attribute or dataclass field reached from one."""
    parts = dotted.split(".")
    for split in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module(".".join(parts[:split]))
        except ImportError:
            continue
        for name in parts[split:]:
            fields = getattr(obj, "__dataclass_fields__", {}) or getattr(obj, "model_fields", {})
            if hasattr(obj, name):
                obj = getattr(obj, name)
            elif name in fields:
                obj = fields[name]
            else:
                return False
        return True
    return False


def test_every_named_laenet_object_resolves() -> None:
    """Every ``laenet.a.b`` the docs and examples name exists; CHANGELOG.md, the history, names old ones too."""
    named = 0
    for path in tracked_text_files():
        if path.suffix != ".md" and path.parent != ROOT / "examples" or path.name == "CHANGELOG.md":
            continue
        for dotted in sorted(set(re.findall(r"\blaenet(?:\.[A-Za-z_]\w*)+", path.read_text(errors="replace")))):
            dotted = dotted.removesuffix(".py").removesuffix(".md")
            assert _resolves(dotted), f"{path.relative_to(ROOT)}: {dotted} does not resolve"
            named += 1
    assert named > 50


HISTORY = re.compile(r"\bissues? #?\d+|\b(?:first|second|third|fourth|fifth) pass\b|\bprevious stop\b", re.IGNORECASE)


def test_user_docs_name_no_issue_numbers_or_passes() -> None:
    """The README and docs/ describe the current state; how it came about belongs to CHANGELOG.md."""
    docs = [ROOT / "README.md", *doc_pages()]
    found = [
        f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)!r}"
        for path in docs
        for text in [path.read_text()]
        for m in HISTORY.finditer(text)
    ]
    assert not found, "history words in user docs (move them to CHANGELOG.md): " + "; ".join(found)
