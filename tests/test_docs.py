"""The documentation's links: every relative link and image in README.md, docs/*.md and
experiments/**/README.md names a file that exists, and every #anchor a heading of the file
it points into (GitHub's heading ids). Plain text only: no jax."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# [text](target) and ![alt](target), an optional "title" after the target
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1")


def doc_files(root: Path = ROOT) -> list[Path]:
  """README.md, docs/*.md and every README.md under experiments/."""
  files = [root / "README.md", *sorted((root / "docs").glob("*.md")),
           *sorted((root / "experiments").rglob("README.md"))]
  return [f for f in files if f.is_file()]


def prose_lines(text: str):
  """(line number, line) for the lines outside fenced code blocks."""
  fenced = False
  for i, line in enumerate(text.splitlines(), 1):
    if FENCE.match(line):
      fenced = not fenced
      continue
    if not fenced:
      yield i, line


def prose(text: str) -> str:
  """The text with fenced code blocks and inline code spans blanked, lines kept in place
  (a link's text may run over a line break)."""
  keep = dict(prose_lines(text))
  return "\n".join(CODE_SPAN.sub("", keep.get(i, ""))
                   for i in range(1, len(text.splitlines()) + 1))


def slug(heading: str) -> str:
  """GitHub's id for a heading: its text (markup removed), lower case, punctuation
  dropped, spaces as hyphens."""
  text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text
  text = text.replace("`", "").replace("*", "")
  text = re.sub(r"[^\w\- ]", "", text.strip().lower())
  return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
  """The ids of the file's headings, duplicates numbered as GitHub numbers them."""
  seen: dict[str, int] = {}
  out = set()
  for _, line in prose_lines(path.read_text()):
    m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
    if not m:
      continue
    s = slug(m.group(1))
    n = seen.get(s, 0)
    seen[s] = n + 1
    out.add(s if n == 0 else f"{s}-{n}")
  return out


def links(path: Path) -> list[tuple[int, str]]:
  """(line, target) of every link and image in the file's prose."""
  text = prose(path.read_text())
  return [(text.count("\n", 0, m.start()) + 1, m.group(1)) for m in LINK.finditer(text)]


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
  """'FILE:LINE: target (why)' for each relative link of `path` that does not resolve."""
  bad = []
  for i, target in links(path):
    if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:
      continue
    file_part, _, anchor = target.partition("#")
    dest = (path.parent / file_part).resolve() if file_part else path
    where = f"{path.relative_to(root)}:{i}: {target}"
    if not dest.exists():
      bad.append(f"{where} (no such file)")
    elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
      bad.append(f"{where} (no heading #{anchor} in {dest.name})")
  return bad


def test_every_relative_link_resolves():
  files = doc_files()
  assert ROOT / "README.md" in files and len(files) > 5
  assert sum(len(links(f)) for f in files) > 50  # the docs do link to each other
  bad = [b for f in files for b in broken_links(f)]
  assert not bad, "broken links:\n" + "\n".join(bad)


def test_checker_finds_broken_links_and_anchors(tmp_path):
  """The checker itself: a missing file, a missing anchor and a missing image are found;
  links inside code, external links and good anchors are not."""
  (tmp_path / "docs").mkdir()
  (tmp_path / "docs" / "a.md").write_text("# A page\n\n## The `lqr` task (`envs/lqr.py`)\n\n"
                                          "## Twice\n\n## Twice\n")
  (tmp_path / "fig.png").write_bytes(b"")
  (tmp_path / "README.md").write_text(
      "[ok](docs/a.md) [ok](docs/a.md#the-lqr-task-envslqrpy) [ok](docs/a.md#twice-1)\n"
      "![ok](fig.png) [ok](https://example.org/x.md) [ok](#top-heading)\n"
      "# Top heading\n"
      "`[in code](missing.md)`\n```\n[in a fence](missing.md)\n```\n"
      "[gone](docs/b.md) ![gone](nope.png) [bad\nanchor](docs/a.md#nope)\n")
  bad = broken_links(tmp_path / "README.md", tmp_path)
  assert [b.split(": ", 1)[1] for b in bad] == [
      "docs/b.md (no such file)", "nope.png (no such file)",
      "docs/a.md#nope (no heading #nope in a.md)"]


def test_readme_is_an_entry_point():
  """At most 300 lines, and the test command is exactly the one CI runs."""
  readme = (ROOT / "README.md").read_text()
  assert len(readme.splitlines()) <= 300
  ci = (ROOT / ".ci" / "run").read_text().splitlines()
  command = [line for line in ci if line.startswith("python -m pytest")]
  assert len(command) == 1 and command[0] in readme


@pytest.mark.parametrize("heading, expected", [
    ("Parallel actors (`--num-envs K`)", "parallel-actors---num-envs-k"),
    ("Table 1 at the paper's budgets", "table-1-at-the-papers-budgets"),
    ("On a GPU: a launch-bound step", "on-a-gpu-a-launch-bound-step"),
])
def test_slug_matches_github(heading, expected):
  assert slug(heading) == expected
