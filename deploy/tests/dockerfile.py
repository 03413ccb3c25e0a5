"""A small Dockerfile reader: instructions with continuation lines joined, grouped into build stages."""

from __future__ import annotations

import fnmatch
import json
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Instruction:
    """One instruction: its keyword (upper case) and the rest of the line, continuations joined."""

    op: str
    rest: str

    def words(self) -> list[str]:
        """The arguments, from JSON (exec) form or shell words."""
        text = self.rest.strip()
        if text.startswith("["):
            return json.loads(text)
        return shlex.split(text)

    def flags(self) -> dict[str, str]:
        """Leading `--name=value` options (COPY --from=..., RUN --mount=...)."""
        out = {}
        for w in self.rest.split():
            if not w.startswith("--"):
                break
            k, _, v = w[2:].partition("=")
            out[k] = v
        return out


@dataclass
class Stage:
    """A FROM ... AS name block."""

    base: str
    name: str
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, op: str) -> list[Instruction]:
        return [i for i in self.instructions if i.op == op]


@dataclass
class Dockerfile:
    """Global ARGs (before the first FROM) and the stages in order."""

    args: dict[str, str]
    stages: list[Stage]

    def stage(self, name: str) -> Stage:
        found = [s for s in self.stages if s.name == name]
        assert len(found) == 1, f"stage {name}: found {len(found)}"
        return found[0]

    def expand(self, text: str) -> str:
        """Substitutes ${NAME} / $NAME with the global ARG defaults."""
        return re.sub(
            r"\$\{(\w+)\}|\$(\w+)",
            lambda m: self.args.get(m.group(1) or m.group(2), m.group(0)),
            text,
        )


def instructions(text: str) -> list[Instruction]:
    lines: list[str] = []
    pending = ""
    for raw in text.splitlines():
        stripped = raw.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        if pending and stripped.startswith("#"):
            continue  # comment lines inside a continued instruction
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        lines.append(pending + stripped)
        pending = ""
    if pending:
        lines.append(pending)
    out = []
    for line in lines:
        op, _, rest = line.partition(" ")
        out.append(Instruction(op.upper(), rest.strip()))
    return out


def parse(path: Path) -> Dockerfile:
    args: dict[str, str] = {}
    stages: list[Stage] = []
    for ins in instructions(path.read_text(encoding="utf-8")):
        if ins.op == "FROM":
            words = ins.rest.split()
            words = [w for w in words if not w.startswith("--platform")]
            assert len(words) == 3 and words[1].upper() == "AS", f"FROM without a stage name: {ins.rest}"
            stages.append(Stage(base=words[0], name=words[2]))
        elif not stages:
            assert ins.op == "ARG", f"{ins.op} before the first FROM"
            k, _, v = ins.rest.partition("=")
            args[k] = v
        else:
            stages[-1].instructions.append(ins)
    return Dockerfile(args=args, stages=stages)


def dockerignore_patterns(path: Path) -> list[str]:
    return [
        line.strip()
        for line in path.read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.strip().startswith("#")
    ]


def ignored(rel: str, patterns: list[str]) -> bool:
    """Whether a context path is excluded (patterns match the path or any of its parents; ! re-includes)."""
    parts = rel.strip("/").split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    result = False
    for pat in patterns:
        negate = pat.startswith("!")
        pat = pat.lstrip("!").strip("/")
        hit = any(fnmatch.fnmatchcase(p, pat) for p in prefixes)
        if pat.startswith("**/"):
            hit = hit or any(fnmatch.fnmatchcase(p.rsplit("/", 1)[-1], pat[3:]) for p in prefixes)
        if hit:
            result = not negate
    return result
