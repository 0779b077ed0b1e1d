"""Build the images `make test-deploy` runs, with podman, on a machine that reaches no container registry.

    python deploy/podman/images.py [--rebuild] [--docker]

1. ``localhost/debian-base:bookworm``: Debian bookworm with python3 and its venv module, made with
   ``debootstrap --variant=minbase`` and ``podman import`` (the Dockerfile's ``BASE``), once; kept
   while the machine keeps its images.
2. ``hgcr:latest`` from the Dockerfile on that base. pip inside the build sees what the host's pip
   sees: the host's pip configuration files, its CA bundle (a machine whose HTTPS goes through an
   intercepting proxy) and the local folders they name are mounted read-only; a CPU wheel of torch in
   a ``find-links`` folder is installed from there (``TORCH_PIP_ARGS``). podman's layer cache makes a
   second build after a code edit cost the last layers only.

3. With ``--docker``: the same image in Docker Engine's store as ``hgcr:latest`` (``podman save |
   docker load``; the image id is the same in both), loaded only where Docker's differs.

Prints one JSON line: the build times, the image's size and what was mounted.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BASE = "localhost/debian-base:bookworm"
IMAGE = "hgcr:latest"
BUILD_STAGE = "hgcr:build"
TORCH = "2.13.0"
CONF = ROOT / "deploy" / "podman" / "containers.conf"


ENV = {**os.environ, "CONTAINERS_CONF": str(CONF)}


def podman(*args: str, check: bool = True, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(["podman", *args], check=check, text=True, env=ENV, **kw)


def image_id(image: str) -> str | None:
    """The image's id, or None where there is no such image."""
    p = podman("image", "inspect", image, "--format", "{{.Id}}", check=False, capture_output=True)
    return (p.stdout.strip() or None) if p.returncode == 0 else None


def make_base() -> float:
    """debootstrap a minimal bookworm with python3 into a temporary folder and import it as BASE."""
    if shutil.which("debootstrap") is None:
        sys.exit("debootstrap is not installed (apt-get install debootstrap); make test-deploy installs it")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="hgcr-base-") as tmp:
        root = Path(tmp) / "rootfs"
        subprocess.run(["debootstrap", "--variant=minbase", "--include=python3,python3-venv", "bookworm", str(root),
                        "http://deb.debian.org/debian"], check=True, stdout=subprocess.DEVNULL)
        archive = Path(tmp) / "rootfs.tar"
        with tarfile.open(archive, "w") as tar:
            tar.add(root, arcname=".")
        podman("import", str(archive), BASE, stdout=subprocess.DEVNULL)
    return time.monotonic() - t0


def pip_sources() -> tuple[list[str], list[str]]:
    """The host's pip configuration files and every local path their values name (CA bundle,
    constraints, find-links folders, file:// indexes), to mount into the build; and the find-links
    folders among them. (Settings only in the host's PIP_* variables are not seen by the build.)"""
    debug = subprocess.run([sys.executable, "-m", "pip", "config", "debug"], capture_output=True, text=True).stdout
    mounts = {m.group(1) for m in re.finditer(r"^\s+(/\S+), exists: True", debug, re.M)}
    links: set[str] = set()
    for line in debug.splitlines():
        key, _, value = line.strip().partition(": ")
        if not value or key.startswith("/"):
            continue
        for item in value.strip("'").split():
            path = item.removeprefix("file://")
            if path.startswith("/") and Path(path).exists():
                mounts.add(str(Path(path).parent) if path.rstrip("/").endswith("/simple") else path)
                if key.endswith("find-links"):
                    links.add(path)
    return sorted(mounts), sorted(links)


def build(rebuild: bool = False) -> dict:
    base_s = None
    if rebuild or image_id(BASE) is None:
        base_s = round(make_base(), 1)
    mounts, links = pip_sources()
    args = ["build", "--build-arg", f"BASE={BASE}", "-t", IMAGE]
    for m in mounts:
        args += ["-v", f"{m}:{m}:ro"]
    wheel = next((w for d in links for w in Path(d).glob(f"torch-{TORCH}+cpu-*.whl")), None)
    if wheel is not None:  # the host's CPU wheel of torch, not the index's
        args += ["--build-arg", f"TORCH=torch=={TORCH}+cpu", "--build-arg", f"TORCH_PIP_ARGS=--find-links {wheel.parent}"]
    if rebuild:
        args.append("--no-cache")
    before = {name: image_id(name) for name in (IMAGE, BUILD_STAGE)}
    t0 = time.monotonic()
    podman(*args, str(ROOT), stdout=subprocess.DEVNULL)
    build_s = round(time.monotonic() - t0, 1)
    # name the build stage (a cache hit, instant), then remove the images these names had before
    # (2-3 GB each): the layers both builds share stay, as the next build's cache ( `image prune`
    # would take the build stage's cached layers with them)
    stage = [a if a != IMAGE else BUILD_STAGE for a in args if a != "--no-cache"]
    podman(*stage, "--target", "build", str(ROOT), stdout=subprocess.DEVNULL)
    for name, old in before.items():
        if old and old != image_id(name):
            podman("rmi", old, check=False, capture_output=True)
    size = int(podman("image", "inspect", IMAGE, "--format", "{{.Size}}", capture_output=True).stdout.strip())
    return {"base_image": BASE, "base_s": base_s, "image": IMAGE, "build_s": build_s, "size_bytes": size,
            "size_gb": round(size / 1e9, 2), "mounted": mounts, "torch_wheel": str(wheel) if wheel else None}


def to_docker() -> float | None:
    """Load IMAGE into Docker Engine where its id there differs from podman's; the seconds it took, or
    None where Docker had it already."""
    ours = image_id(IMAGE)
    theirs = subprocess.run(["docker", "image", "inspect", IMAGE, "--format", "{{.Id}}"], capture_output=True,
                            text=True).stdout.strip().removeprefix("sha256:")
    if ours and theirs == ours.removeprefix("sha256:"):
        return None
    t0 = time.monotonic()
    save = subprocess.Popen(["podman", "save", "--format", "docker-archive", IMAGE], stdout=subprocess.PIPE, env=ENV)
    loaded = subprocess.run(["docker", "load"], stdin=save.stdout, capture_output=True, text=True, check=True).stdout
    if save.wait() != 0:
        sys.exit(f"podman save {IMAGE} exited {save.returncode}")
    name = loaded.strip().rpartition("Loaded image: ")[2] or IMAGE  # podman names it localhost/hgcr:latest
    if name != IMAGE:
        subprocess.run(["docker", "tag", name, IMAGE], check=True)
    if theirs:  # the image the name had before (2 GB): Docker keeps it, untagged, until told otherwise
        subprocess.run(["docker", "rmi", theirs], capture_output=True)
    return round(time.monotonic() - t0, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rebuild", action="store_true", help="the base again, and the image without its layer cache")
    ap.add_argument("--docker", action="store_true", help="and load the image into Docker Engine")
    a = ap.parse_args()
    out = build(a.rebuild)
    if a.docker:
        out["docker_load_s"] = to_docker()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
