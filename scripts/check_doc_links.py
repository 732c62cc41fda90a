"""Checks that every relative link in the repository's Markdown resolves: the file exists and,
for `page.md#anchor`, the page has a heading with that GitHub-style anchor. Links outside the
repository (http:, mailto:, or a path that leaves the repository) are reported as errors too.

Usage: python3 scripts/check_doc_links.py [--expect docs/page.md ...]
`--expect` names pages that may be missing yet (written on another branch); links to them are
listed but do not fail. Exits 1 when a link does not resolve.
"""
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^\s*```")


def slug(heading):
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path):
    found, fenced = set(), False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced and line.startswith("#"):
            found.add(slug(line.lstrip("#")))
    return found


def links(path):
    fenced = False
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            for match in LINK.finditer(re.sub(r"`[^`]*`", "", line)):
                yield number, match.group(1)


def main(argv):
    expected = {str(pathlib.Path(p)) for p in argv[argv.index("--expect") + 1:]} if "--expect" in argv else set()
    pages = [p for p in ROOT.rglob("*.md") if not any(part in ("target", "data", ".git") for part in p.relative_to(ROOT).parts)]
    errors, pending, checked = [], set(), 0
    for page in sorted(pages):
        for number, target in links(page):
            checked += 1
            where = f"{page.relative_to(ROOT)}:{number}: {target}"
            if re.match(r"^[a-z]+:", target):
                errors.append(f"{where}: links outside the repository")
                continue
            file_part, _, anchor = target.partition("#")
            resolved = (page.parent / file_part).resolve() if file_part else page
            try:
                relative = str(resolved.relative_to(ROOT))
            except ValueError:
                errors.append(f"{where}: leaves the repository")
                continue
            if not resolved.exists():
                if relative in expected:
                    pending.add(relative)
                else:
                    errors.append(f"{where}: no such file")
            elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
                errors.append(f"{where}: no heading #{anchor} in {relative}")
    print(f"{checked} links in {len(pages)} pages")
    for page in sorted(pending):
        print(f"expected, not here yet: {page}")
    for error in errors:
        print(error)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
