"""The installed stubs match the repository's current proto."""

from __future__ import annotations

from pathlib import Path

from google.protobuf.descriptor_pb2 import (
    DescriptorProto,
    FileDescriptorProto,
    FileDescriptorSet,
)

import freepush
from freepush import pb, pb_grpc

REPO_ROOT = Path(__file__).resolve().parents[3]
PROTO_ROOT = REPO_ROOT / "proto"
API_PROTO = "freepush/v1/freepush.proto"


def compile_repo_proto(tmp_path: Path) -> FileDescriptorProto:
    from grpc_tools import protoc

    out = tmp_path / "freepush.desc"
    rc = protoc.main(
        [
            "grpc_tools.protoc",
            f"--proto_path={PROTO_ROOT}",
            f"--descriptor_set_out={out}",
            API_PROTO,
        ]
    )
    assert rc == 0, "protoc failed on the repository's proto"
    files = FileDescriptorSet.FromString(out.read_bytes()).file
    assert [f.name for f in files] == [API_PROTO]
    return files[0]


def _strip_json_names(messages: list[DescriptorProto]) -> None:
    for m in messages:
        for f in m.field:
            f.ClearField("json_name")
        _strip_json_names(list(m.nested_type))


def summary(fd: FileDescriptorProto) -> set[str]:
    """One line per message field, enum value and method: readable diffs."""
    lines: set[str] = set()

    def walk(prefix: str, messages: list[DescriptorProto]) -> None:
        for m in messages:
            for f in m.field:
                lines.add(
                    f"{prefix}{m.name}.{f.name} = {f.number} ({f.type}, {f.label}, {f.type_name})"
                )
            walk(f"{prefix}{m.name}.", list(m.nested_type))

    walk("", list(fd.message_type))
    for e in fd.enum_type:
        lines.update(f"{e.name}.{v.name} = {v.number}" for v in e.value)
    for s in fd.service:
        lines.update(
            f"{s.name}.{m.name}({m.input_type}) -> {m.output_type} "
            f"[{m.client_streaming}, {m.server_streaming}]"
            for m in s.method
        )
    return lines


def test_generated_descriptor_is_the_current_proto(tmp_path: Path) -> None:
    current = compile_repo_proto(tmp_path)
    installed = FileDescriptorProto()
    pb.DESCRIPTOR.CopyToProto(installed)
    missing = sorted(summary(current) - summary(installed))
    extra = sorted(summary(installed) - summary(current))
    assert not missing and not extra, (
        "the installed freepush stubs differ from proto/freepush/v1/freepush.proto; "
        f"reinstall the package.\nonly in the proto: {missing}\nonly in the stubs: {extra}"
    )
    for fd in (current, installed):
        _strip_json_names(list(fd.message_type))
    assert installed == current


def test_stub_has_every_rpc_of_the_service() -> None:
    service = pb.DESCRIPTOR.services_by_name["FreePush"]
    assert {m.name for m in service.methods} >= {"Control", "Plan", "Simulate", "GetStats"}
    stub_methods = vars(pb_grpc.FreePushStub(_NoChannel()))
    for method in service.methods:
        assert method.name in stub_methods, f"FreePushStub lacks {method.name}"
    assert freepush.pb is pb


class _NoChannel:
    """Enough of a channel for the generated stub's constructor."""

    def _multi(self, *args: object, **kwargs: object) -> object:
        return object()

    unary_unary = unary_stream = stream_unary = stream_stream = _multi
