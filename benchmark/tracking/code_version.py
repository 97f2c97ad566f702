"""Which code made a result: the git commit and uncommitted changes of the running package, and
a hash of the code that can move a number (the package's Python source, comments, docstrings and
formatting normalised away, and its presets), which ``scenecl report --check`` compares."""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import os
import subprocess
from collections.abc import Iterable
from pathlib import Path

import yaml

PACKAGE_ROOT = Path(__file__).resolve().parents[2]  # the scenecl package (= repository) root


# a run's own output and the docs are not code: changes to them do not change a result
CODE = (".", ":(exclude)results", ":(exclude)*.md")


PRESETS = "configs"  # the package's YAML presets: their values are defaults of a run


def _git(*args: str, repo: Path = PACKAGE_ROOT) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True,
                             timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def code_state(repo: Path = PACKAGE_ROOT) -> tuple[str | None, list[str]]:
    """(HEAD commit, tracked code files (not results/ or docs) with uncommitted changes) of the
    checkout rooted at ``repo``; (None, []) when it is not one (an installed wheel)."""
    top = _git("rev-parse", "--show-toplevel", repo=repo)
    if top is None or Path(top).resolve() != Path(repo).resolve():
        return None, []
    changed = _git("diff", "--name-only", "HEAD", "--", *CODE, repo=repo)
    return _git("rev-parse", "HEAD", repo=repo), changed.splitlines() if changed else []


@functools.cache
def _running_code() -> tuple[str | None, list[str]]:
    """The state of this process's code, taken once at first use (the runner's tracker asks
    first): an edit or a commit made while a long run goes on is not the code that ran."""
    running_code_hash()  # taken with it
    return code_state()


def git_commit() -> tuple[str | None, bool]:
    """(commit of the code that runs, whether it has uncommitted changes outside results/)."""
    commit, changed = _running_code()
    return commit, bool(changed)


def code_files(paths: Iterable[str]) -> list[str]:
    """The files among ``paths`` (relative to the package root, ``/``-separated) whose content can
    move a number: the modules of the root and of its sub-packages (folders with an
    ``__init__.py``; not ``tests/``) and the presets; sorted."""
    paths = set(paths)

    def in_package(folder: list[str]) -> bool:
        return (not folder or folder[0] != "tests") and all(
            "/".join([*folder[:i], "__init__.py"]) in paths for i in range(1, len(folder) + 1))

    out = []
    for p in paths:
        *folder, name = p.split("/")
        if (name.endswith(".py") and in_package(folder)) or (folder == [PRESETS]
                                                             and name.endswith(".yaml")):
            out.append(p)
    return sorted(out)


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) \
                and node.body and isinstance(node.body[0], ast.Expr) \
                and isinstance(node.body[0].value, ast.Constant) \
                and isinstance(node.body[0].value.value, str):
            node.body = node.body[1:] or [ast.Pass()]
    return tree


def _normalised(path: str, source: bytes) -> bytes:
    """What of a file can move a number: a module's AST without docstrings (no comments,
    formatting or line numbers), a preset's values; the bytes of one that does not parse."""
    try:
        if path.endswith(".py"):
            return ast.dump(_strip_docstrings(ast.parse(source))).encode()
        return json.dumps(yaml.safe_load(source), sort_keys=True).encode()
    except (SyntaxError, ValueError, yaml.YAMLError):
        return source


def code_hash(sources: dict[str, bytes]) -> str:
    """Hash of the code :func:`code_files` picks out of ``sources`` (path → content),
    normalised: a change to comments, docstrings or formatting keeps it. An AST is that of this
    Python version: compare hashes made by the same minor version."""
    h = hashlib.sha256()
    for path in code_files(sources):
        h.update(path.encode() + b"\0" + _normalised(path, sources[path]) + b"\0")
    return h.hexdigest()[:16]


def package_sources(root: Path) -> dict[str, bytes]:
    """The package's files under ``root`` that :func:`code_files` may pick."""
    out = {}
    for folder, dirs, files in os.walk(root):
        rel = Path(folder).relative_to(root)
        dirs[:] = sorted(d for d in dirs if (Path(folder, d, "__init__.py").is_file()
                                              or rel == Path() and d == PRESETS))
        for f in files:
            out[(rel / f).as_posix()] = Path(folder, f).read_bytes()
    return out


def commit_sources(repo: Path, commit: str) -> dict[str, bytes] | None:
    """The files of ``commit`` in the checkout ``repo`` that :func:`code_files` picks (None
    when git cannot give them)."""
    names = _git("ls-tree", "-r", "--name-only", commit, repo=repo)
    if names is None:
        return None
    wanted = code_files(names.splitlines())
    try:  # one process for all the files: each is "<sha> blob <size>\n<content>\n"
        out = subprocess.run(["git", "-C", str(repo), "cat-file", "--batch"], check=True,
                             input="".join(f"{commit}:{p}\n" for p in wanted).encode(),
                             capture_output=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    sources, at = {}, 0
    for path in wanted:
        header_end = out.index(b"\n", at)
        size = int(out[at:header_end].split()[2])
        sources[path] = out[header_end + 1:header_end + 1 + size]
        at = header_end + 1 + size + 1
    return sources


@functools.cache
def commit_code_hash(repo: Path, commit: str) -> str | None:
    """:func:`code_hash` of a commit's files (None when git cannot give them)."""
    sources = commit_sources(repo, commit)
    return None if sources is None else code_hash(sources)


@functools.cache
def running_code_hash() -> str:
    """:func:`code_hash` of this process's code, taken once at first use (see
    :func:`_running_code`)."""
    return code_hash(package_sources(PACKAGE_ROOT))


def _code_commits(repo: Path, since: str) -> list[tuple[str, list[str]]]:
    """(``<sha> <subject>``, code files it touches) of each commit between ``since`` and HEAD
    that touches code (both sides when ``since`` is not an ancestor of HEAD)."""
    out = _git("log", "--format=%x00%h %s", "--name-only", f"{since}...HEAD", "--", *CODE,
               repo=repo) or ""
    blocks = [b.strip().splitlines() for b in out.split("\0")[1:]]
    return [(b[0], [f for f in b[1:] if f]) for b in blocks]
