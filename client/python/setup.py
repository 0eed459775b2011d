"""Build step of the freepush client: generates the gRPC stubs.

``build_py`` runs ``grpc_tools.protoc`` on

* ``freepush/v1/freepush.proto``, the service's API, taken from the
  repository (``../../proto``) when building inside it, else from the copy
  under ``protos/`` that ``sdist`` puts into source distributions; and
* ``protos/freepush/vendor/*.proto``, the client's wire-compatible copies
  of ``google.rpc.Status``/``BadRequest`` and the health check messages,

writing ``*_pb2.py``, ``*_pb2.pyi`` and ``*_pb2_grpc.py`` into the built
package, so the stubs always match the proto they are built from. The
runtime requirements are the ``grpcio`` and ``protobuf`` versions that the
generating grpcio-tools requires, since the generated code checks for them.
"""

from __future__ import annotations

import os
import re
import shutil
from importlib import metadata
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).parent.resolve()
#: The API proto, relative to its include root.
API_PROTO = "freepush/v1/freepush.proto"
#: Where the repository keeps it.
REPO_PROTO_ROOT = HERE.parent.parent / "proto"
#: The client's own protos, and the API proto's copy in an sdist.
LOCAL_PROTO_ROOT = HERE / "protos"
VENDOR_PROTOS = sorted(
    p.relative_to(LOCAL_PROTO_ROOT).as_posix()
    for p in (LOCAL_PROTO_ROOT / "freepush" / "vendor").glob("*.proto")
)


def api_proto_root() -> Path:
    """The include root holding ``freepush/v1/freepush.proto``:
    ``$FREEPUSH_PROTO_DIR``, else the repository's ``proto/``, else the
    copy in an sdist."""
    override = os.environ.get("FREEPUSH_PROTO_DIR")
    candidates = [Path(override)] if override else [REPO_PROTO_ROOT, LOCAL_PROTO_ROOT]
    for root in candidates:
        if (root / API_PROTO).is_file():
            return root
    searched = ", ".join(str(c / API_PROTO) for c in candidates)
    raise SystemExit(f"freepush: cannot find {API_PROTO} (looked for {searched})")


def protoc(include: Path, out: Path, files: list[str], grpc: bool) -> None:
    from grpc_tools import protoc as grpc_protoc

    out.mkdir(parents=True, exist_ok=True)
    args = [
        "grpc_tools.protoc",
        f"--proto_path={include}",
        f"--python_out={out}",
        f"--pyi_out={out}",
    ]
    if grpc:
        args.append(f"--grpc_python_out={out}")
    args += [str(include / f) for f in files]
    if grpc_protoc.main(args) != 0:
        raise SystemExit(f"freepush: protoc failed on {', '.join(files)}")


def generate(out: Path) -> None:
    """Writes the generated modules under ``out`` (the directory holding
    the ``freepush`` package)."""
    protoc(api_proto_root(), out, [API_PROTO], grpc=True)
    protoc(LOCAL_PROTO_ROOT, out, VENDOR_PROTOS, grpc=False)


class BuildPyWithStubs(build_py):
    """``build_py`` that also generates the stubs (into the source tree for
    editable installs, which import from it)."""

    def run(self) -> None:
        super().run()
        if self.dry_run:
            return
        target = HERE / "src" if getattr(self, "editable_mode", False) else Path(self.build_lib)
        generate(target)


class SdistWithProto(sdist):
    """``sdist`` that puts a copy of the API proto into the archive, so a
    wheel can be built from it outside the repository."""

    def make_release_tree(self, base_dir: str, files: list[str]) -> None:
        super().make_release_tree(base_dir, files)
        root = api_proto_root()
        dest = Path(base_dir) / "protos" / API_PROTO
        if root.resolve() != LOCAL_PROTO_ROOT.resolve():
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.exists():
                dest.unlink()  # may be a hard link into the source tree
            shutil.copyfile(root / API_PROTO, dest)


def runtime_requirements() -> list[str]:
    """``grpcio`` and ``protobuf`` as the generating grpcio-tools requires
    them (its generated code refuses older runtimes)."""
    fallback = ["grpcio>=1.62", "protobuf>=4.25"]
    try:
        tools_version = metadata.version("grpcio-tools")
        requires = metadata.requires("grpcio-tools") or []
    except metadata.PackageNotFoundError:
        return fallback
    wanted: dict[str, str] = {}
    for requirement in requires:
        if ";" in requirement:  # environment markers: not for the runtime pins
            continue
        m = re.match(r"^\s*(grpcio|protobuf)\s*(.*)$", requirement)
        if m:
            wanted[m.group(1)] = f"{m.group(1)}{m.group(2).strip()}"
    wanted.setdefault("grpcio", f"grpcio>={tools_version}")
    wanted.setdefault("protobuf", fallback[1])
    return [wanted["grpcio"], wanted["protobuf"]]


setup(
    install_requires=runtime_requirements(),
    cmdclass={"build_py": BuildPyWithStubs, "sdist": SdistWithProto},
)
