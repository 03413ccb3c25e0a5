"""Render deploy/helm/abp-server with the Go renderer (deploy/helm/render) and parse the result.

Helm cannot be installed here, so the chart is rendered by a small Go program built on text/template,
the engine Helm uses; this module converts the YAML inputs to JSON for it (the Go standard library has
no YAML parser) and parses the rendered documents back with PyYAML.

    python deploy/tests/chart.py [-f extra-values.yaml ...] [--set-json '{"tls": {"enabled": true}}']
prints the manifests, as `helm template` would.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
CHART = DEPLOY / "helm" / "abp-server"
RENDER_SRC = DEPLOY / "helm" / "render"
RENDER_ENV = "ABP_HELM_RENDER"
RELEASE = "abp"
NAMESPACE = "robots"
# The one value the chart's defaults require: bearer tokens are on, so it needs their Secret.
REQUIRED: dict[str, Any] = {"auth": {"existingSecret": "abp-tokens"}}


def with_required(overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """`overrides` over REQUIRED (nested keys merged, as Helm merges values layers)."""

    def merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
        out = dict(base)
        for k, v in top.items():
            out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        return out

    return merge(REQUIRED, overrides or {})


@dataclass
class Rendered:
    """A rendered chart: the parsed documents, their raw text and NOTES.txt."""

    docs: list[dict[str, Any]]
    text: str
    notes: str

    def by_kind(self, kind: str) -> list[dict[str, Any]]:
        return [d for d in self.docs if d.get("kind") == kind]

    def one(self, kind: str) -> dict[str, Any]:
        found = self.by_kind(kind)
        if len(found) != 1:
            raise AssertionError(f"expected one {kind}, found {len(found)}")
        return found[0]


def build_renderer(out_dir: Path) -> Path:
    """Builds the Go renderer into out_dir (or returns $ABP_HELM_RENDER when set)."""
    given = os.environ.get(RENDER_ENV)
    if given:
        path = Path(given)
        if not path.is_file():
            raise RuntimeError(f"{RENDER_ENV}={given} does not exist")
        return path
    go = shutil.which("go")
    if go is None:
        raise RuntimeError("Go is not installed: `make deploy-check` installs golang-go")
    exe = out_dir / "helm-render"
    subprocess.run([go, "build", "-o", str(exe), "."], cwd=RENDER_SRC, check=True)
    return exe


def load_yaml(path: Path) -> Any:
    with path.open(encoding="utf-8") as f:
        return yaml.safe_load(f)


def render(
    renderer: Path,
    values_files: list[Path] | None = None,
    overrides: dict[str, Any] | None = None,
) -> Rendered:
    """Renders the chart with values.yaml, then each of values_files, then overrides (Helm's order)."""
    layers = [load_yaml(CHART / "values.yaml")]
    layers += [load_yaml(p) or {} for p in values_files or []]
    if overrides:
        layers.append(overrides)
    with tempfile.TemporaryDirectory() as tmp:
        tmpdir = Path(tmp)
        meta = tmpdir / "chart.json"
        meta.write_text(json.dumps(load_yaml(CHART / "Chart.yaml")))
        args = [str(renderer), "-chart", str(CHART), "-chart-meta", str(meta)]
        for i, layer in enumerate(layers):
            p = tmpdir / f"values-{i}.json"
            p.write_text(json.dumps(layer))
            args += ["-values", str(p)]
        notes = tmpdir / "NOTES.txt"
        args += ["-release", RELEASE, "-namespace", NAMESPACE, "-notes", str(notes)]
        proc = subprocess.run(args, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"render failed: {proc.stderr.strip()}")
        docs = [d for d in yaml.safe_load_all(proc.stdout) if d is not None]
        return Rendered(docs=docs, text=proc.stdout, notes=notes.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-f", "--values", type=Path, action="append", default=[], help="extra values file")
    ap.add_argument("--set-json", default=None, help="values override as JSON")
    ap.add_argument("--notes", action="store_true", help="print NOTES.txt after the manifests")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = render(
            build_renderer(Path(tmp)),
            args.values,
            json.loads(args.set_json) if args.set_json else None,
        )
    sys.stdout.write(out.text)
    if args.notes:
        sys.stdout.write("\n# NOTES.txt\n" + out.notes + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
