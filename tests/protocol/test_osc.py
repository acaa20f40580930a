"""OSC output: layout, sizes, presets, python-osc parsing, and a real third-party receiver."""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.parsing import osc_types

from mocaplabel.errors import ProtocolError
from mocaplabel.protocol import (
    PROFILES,
    ErrorCode,
    LabeledFrame,
    OscEncoder,
    SubjectFrame,
    SubjectInfo,
    convert_points,
    join_time,
    osc_datagrams,
    split_time,
)
from mocaplabel.protocol.osc import BUNDLE_HEADER

NAN = float("nan")


def crowd(
    n_subjects: int = 10, n_markers: int = 45, n_unlabeled: int = 100, seed: int = 0
) -> tuple[LabeledFrame, tuple[SubjectInfo, ...]]:
    rng = np.random.default_rng(seed)
    infos = tuple(
        SubjectInfo(f"Subject{s:02d}", tuple(f"Marker{m:02d}" for m in range(n_markers)))
        for s in range(n_subjects)
    )
    subjects = []
    for s in range(n_subjects):
        pos = rng.normal(0, 500, (n_markers, 3)).astype(np.float32)
        flags = np.full(n_markers, 0x02 | 0x08, np.uint8)
        occluded = rng.random(n_markers) < 0.2
        pos[occluded] = NAN
        flags[occluded] = 0x01 | 0x08
        recovered = ~occluded & (rng.random(n_markers) < 0.1)
        flags[recovered] = 0x04 | 0x08
        index = np.where(occluded | recovered, -1, np.arange(n_markers)).astype(np.int32)
        subjects.append(
            SubjectFrame(infos[s].name, pos, flags, index, rng.random(n_markers).astype(np.float32))
        )
    frame = LabeledFrame(
        "lab1",
        123,
        4567,
        1_234_567_890_123,
        1_765_752_000_000_000,
        1_765_752_000_002_000,
        tuple(subjects),
        rng.normal(0, 1000, (n_unlabeled, 3)).astype(np.float32),
        rng.integers(0, 10_000, n_unlabeled).astype(np.int32),
        np.arange(n_unlabeled, dtype=np.int32),
    )
    return frame, infos


def type_tags(message: OscMessage) -> str:
    _, index = osc_types.get_string(message.dgram, 0)
    tags, _ = osc_types.get_string(message.dgram, index)
    return tags


def parse(datagrams: list[bytes]) -> list[OscMessage]:
    out: list[OscMessage] = []
    for d in datagrams:
        assert OscBundle.dgram_is_bundle(d)
        assert d[:16] == BUNDLE_HEADER  # "#bundle\0" and timetag 1 = immediately
        bundle = OscBundle(d)
        assert bundle.timestamp == IMMEDIATELY
        for item in bundle:
            assert isinstance(item, OscMessage)
            out.append(item)
    return out


@pytest.mark.parametrize("profile", [PROFILES["default"], PROFILES["oscjack"]])
def test_every_datagram_fits_the_profile(profile: int) -> None:
    frame, infos = crowd()
    datagrams = osc_datagrams(frame, subjects=infos, profile=profile)
    assert len(datagrams) > 1
    assert all(len(d) <= profile for d in datagrams)
    assert all(len(d) % 4 == 0 for d in datagrams)
    # greedy packing: no datagram but the last could have taken the next one's first message
    messages = [parse([d]) for d in datagrams]
    for d, following in zip(datagrams[:-1], messages[1:], strict=True):
        assert len(d) + 4 + len(following[0].dgram) > profile


def test_profiles() -> None:
    assert PROFILES == {"default": 1472, "oscjack": 4096}


def test_layout_header_markers_unlabeled_end() -> None:
    frame, infos = crowd()
    datagrams = osc_datagrams(frame, subjects=infos, profile=1472)
    first, last = parse(datagrams[:1]), parse(datagrams[-1:])
    assert first[0].address == "/mocap/lab1/frame"
    assert last[-1].address == "/mocap/lab1/frame/end"
    messages = parse(datagrams)
    assert [m.address for m in messages].count("/mocap/lab1/frame") == 1
    assert [m.address for m in messages].count("/mocap/lab1/frame/end") == 1

    header = messages[0]
    assert type_tags(header) == ",iiii"
    number, hi, lo, n_subjects = header.params
    assert number == 4567 and n_subjects == 10
    assert join_time(hi, lo) == 1_234_567_890_123
    assert type_tags(messages[-1]) == ",i" and messages[-1].params == [4567]

    markers = [m for m in messages[1:-1] if not m.address.endswith("/unlabeled")]
    expected = []
    for subject, info in zip(frame.subjects, infos, strict=True):
        for i, name in enumerate(info.markers):
            if np.all(np.isfinite(subject.positions[i])):
                expected.append((f"/mocap/lab1/{subject.name}/{name}", i, subject))
    assert [m.address for m in markers] == [e[0] for e in expected]
    for message, (_, i, subject) in zip(markers, expected, strict=True):
        assert type_tags(message) == ",fffi"
        x, y, z, flags = message.params
        assert np.array_equal(np.array([x, y, z], np.float32), subject.positions[i])
        assert flags == subject.flags[i]
        assert flags & 0x06  # measured or recovered: occluded markers are not sent


def test_unlabeled_chunks_cover_every_point() -> None:
    frame, infos = crowd(n_unlabeled=1000)
    for profile in (1472, 4096):
        messages = parse(osc_datagrams(frame, subjects=infos, profile=profile))
        chunks = [m for m in messages if m.address == "/mocap/lab1/unlabeled"]
        assert len(chunks) > 1
        xyz, ids, expected_first = [], [], 0
        for chunk in chunks:
            assert type_tags(chunk) == ",iibb"
            first, total, blob_xyz, blob_ids = chunk.params
            assert first == expected_first and total == 1000
            pts = np.frombuffer(blob_xyz, "<f4").reshape(-1, 3)
            assert len(blob_ids) == 4 * len(pts) and len(pts) >= 1
            xyz.append(pts)
            ids.append(np.frombuffer(blob_ids, "<i4"))
            expected_first += len(pts)
        assert expected_first == 1000
        assert np.array_equal(np.concatenate(xyz), frame.unlabeled)
        assert np.array_equal(np.concatenate(ids), frame.unlabeled_ids)


def test_without_unlabeled_and_without_points() -> None:
    frame, _ = crowd(n_unlabeled=30)
    addresses = [m.address for m in parse(osc_datagrams(frame, include_unlabeled=False))]
    assert "/mocap/lab1/unlabeled" not in addresses
    empty = LabeledFrame("e", 1, -1, -1, 0, 99, (), np.zeros((0, 3), np.float32), [], [])  # type: ignore[arg-type]
    messages = parse(osc_datagrams(empty))
    assert [m.address for m in messages] == ["/mocap/e/frame", "/mocap/e/frame/end"]
    assert messages[0].params == [1, 0, 99, 0]  # seq and publish time stand in for unknowns


def test_only_i_f_s_b_types_are_used() -> None:
    frame, infos = crowd(n_subjects=2, n_markers=5, n_unlabeled=5)
    for message in parse(osc_datagrams(frame, subjects=infos)):
        assert set(type_tags(message)[1:]) <= set("ifsb")


def test_unnamed_markers_are_addressed_by_index() -> None:
    frame, _ = crowd(n_subjects=1, n_markers=3, n_unlabeled=0)
    addresses = [m.address for m in parse(osc_datagrams(frame, subjects={"Subject00": ["a"]}))]
    markers = [a for a in addresses if a.count("/") == 4 and not a.endswith("/end")]
    assert all(a.split("/")[-1] in {"a", "1", "2"} for a in markers)


def test_datagrams_are_byte_identical_to_python_osc_builders() -> None:
    """Rebuild every message with OscMessageBuilder and every datagram with OscBundleBuilder."""
    frame, infos = crowd(n_subjects=3, n_markers=20, n_unlabeled=70)
    for preset in ("raw", "unity", "unreal"):
        for d in osc_datagrams(frame, subjects=infos, preset=preset, profile=1472):
            bundle = OscBundleBuilder(IMMEDIATELY)
            for message in OscBundle(d):
                builder = OscMessageBuilder(message.address)
                for tag, value in zip(type_tags(message)[1:], message.params, strict=True):
                    builder.add_arg(value, tag)
                bundle.add_content(builder.build())
            assert bundle.build().dgram == d


def test_time_split() -> None:
    for t in (0, 1, -1, 2**31 - 1, 2**31, 2**32, 2**32 + 5, 1_765_752_000_002_000, 2**63 - 1):
        hi, lo = split_time(t)
        assert -(2**31) <= hi < 2**31 and -(2**31) <= lo < 2**31
        assert join_time(hi, lo) == t


def test_frame_number_wraps_to_int32() -> None:
    frame, _ = crowd(n_subjects=1, n_markers=1, n_unlabeled=0)
    big = LabeledFrame(
        "lab1",
        1,
        2**31 + 5,
        -1,
        0,
        77,
        frame.subjects,
        frame.unlabeled,
        frame.unlabeled_ids,
        frame.unlabeled_index,
    )
    header = parse(osc_datagrams(big)[:1])[0]
    assert header.params[0] == -(2**31) + 5
    assert join_time(header.params[1], header.params[2]) == 77


def test_presets_convert_axes_and_units() -> None:
    mm = np.array([[1000.0, 2000.0, 3000.0], [NAN, NAN, NAN]])
    raw = convert_points(mm, "raw")
    assert raw.dtype == np.float32 and np.array_equal(raw, mm.astype(np.float32), equal_nan=True)
    unity = convert_points(mm, "unity")
    assert np.allclose(unity[0], [1.0, 3.0, 2.0]) and np.all(np.isnan(unity[1]))
    unreal = convert_points(mm, "unreal")
    assert np.allclose(unreal[0], [100.0, -200.0, 300.0])
    assert np.allclose(convert_points(mm / 10, "unreal", "cm")[0], [100.0, -200.0, 300.0])
    assert np.allclose(convert_points(mm / 1000, "unity", "m")[0], [1.0, 3.0, 2.0])
    assert np.allclose(convert_points(mm / 1000, "raw", "m")[0], [1.0, 2.0, 3.0])  # as received
    with pytest.raises(ProtocolError):
        convert_points(mm, "blender")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        convert_points(mm, "unity", "ft")
    with pytest.raises(ProtocolError):
        convert_points(np.zeros((2, 2)), "unity")


@pytest.mark.parametrize("preset", ["unity", "unreal"])
def test_presets_apply_to_markers_and_unlabeled(preset: Any) -> None:
    frame, infos = crowd(n_subjects=1, n_markers=4, n_unlabeled=3)
    messages = parse(osc_datagrams(frame, subjects=infos, preset=preset, units="mm"))
    subject = frame.subjects[0]
    expected = convert_points(subject.positions, preset)
    for m in messages:
        if m.address.startswith("/mocap/lab1/Subject00/"):
            i = infos[0].markers.index(m.address.rsplit("/", 1)[1])
            assert np.array_equal(np.array(m.params[:3], np.float32), expected[i])
        if m.address == "/mocap/lab1/unlabeled":
            pts = np.frombuffer(m.params[2], "<f4").reshape(-1, 3)
            assert np.array_equal(pts, convert_points(frame.unlabeled, preset))


def test_a_message_that_cannot_fit_is_too_large() -> None:
    long = "x" * 64
    info = (SubjectInfo(long, (long,)),)
    sf = SubjectFrame(long, np.zeros((1, 3), np.float32), [2], [0], [1.0])  # type: ignore[arg-type]
    frame = LabeledFrame(long, 1, 1, 1, 1, 1, (sf,), np.zeros((0, 3), np.float32), [], [])  # type: ignore[arg-type]
    with pytest.raises(ProtocolError) as exc:
        osc_datagrams(frame, subjects=info, profile=128)
    assert exc.value.code is ErrorCode.TOO_LARGE
    assert all(len(d) <= 256 for d in osc_datagrams(frame, subjects=info, profile=256))


def test_bad_encoder_settings() -> None:
    kwargs: Any
    for kwargs in ({"profile": 10}, {"profile": 70000}, {"preset": "maya"}, {"units": "in"}):
        with pytest.raises(ProtocolError):
            OscEncoder((), **kwargs)


def test_encoder_reuse_gives_the_same_datagrams() -> None:
    frame, infos = crowd()
    encoder = OscEncoder(infos, preset="unity", profile=4096)
    assert encoder.datagrams(frame) == encoder.datagrams(frame)
    assert encoder.datagrams(frame) == osc_datagrams(
        frame, subjects=infos, preset="unity", profile=4096
    )


# ----------------------------------------------------------------------------- oscdump


OSCDUMP = shutil.which("oscdump")


@pytest.fixture
def oscdump() -> Iterator[tuple[int, list[str]]]:
    """A running ``oscdump`` (Debian liblo-tools) on a free loopback port, and its output lines."""
    if OSCDUMP is None:
        pytest.skip("oscdump not found: install Debian's liblo-tools (apt-get install liblo-tools)")
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    proc = subprocess.Popen(
        [OSCDUMP, "-L", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout or ()), daemon=True)
    reader.start()
    try:
        yield port, lines
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        reader.join(timeout=5)


def _wait_for(lines: list[str], predicate: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate(lines):
            return
        time.sleep(0.02)
    raise AssertionError(f"oscdump did not print the expected lines; got {lines[-5:]!r}")


def test_oscdump_receives_the_frame(oscdump: tuple[int, list[str]]) -> None:
    port, lines = oscdump
    frame, infos = crowd(n_subjects=2, n_markers=6, n_unlabeled=150, seed=3)
    datagrams = osc_datagrams(frame, subjects=infos, profile=1472)
    assert len(datagrams) > 1
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # oscdump prints nothing when ready: probe until a message comes back
        probe = OscBundleBuilder(IMMEDIATELY)
        probe.add_content(OscMessageBuilder("/probe").build())
        deadline = time.monotonic() + 10
        while not any("/probe" in line for line in lines) and time.monotonic() < deadline:
            sock.sendto(probe.build().dgram, ("127.0.0.1", port))
            time.sleep(0.05)
        for d in datagrams:
            sock.sendto(d, ("127.0.0.1", port))
            time.sleep(0.002)  # loopback, but do not overrun the receiver's socket buffer
        _wait_for(lines, lambda ls: any("/mocap/lab1/frame/end" in line for line in ls))
    finally:
        sock.close()

    dumped = [line.split(None, 1)[1].split() for line in lines if "/mocap/" in line]
    by_address = {parts[0]: parts for parts in dumped}
    header = by_address["/mocap/lab1/frame"]
    hi, lo = split_time(frame.source_time_us)
    assert header[1:] == ["iiii", str(frame.source_frame), str(hi), str(lo), "2"]
    assert by_address["/mocap/lab1/frame/end"][1:] == ["i", str(frame.source_frame)]
    sent = 0
    for subject, info in zip(frame.subjects, infos, strict=True):
        for i, name in enumerate(info.markers):
            address = f"/mocap/lab1/{subject.name}/{name}"
            if not np.all(np.isfinite(subject.positions[i])):
                assert address not in by_address
                continue
            sent += 1
            parts = by_address[address]
            assert parts[1] == "fffi"
            assert np.allclose([float(v) for v in parts[2:5]], subject.positions[i], atol=1e-5)
            assert int(parts[5]) == subject.flags[i]
    assert sent > 0
    unlabeled = [p for p in dumped if p[0] == "/mocap/lab1/unlabeled"]
    assert len(unlabeled) >= 2
    assert all(p[1] == "iibb" and p[3] == "150" for p in unlabeled)
    assert sum(int(p[4].strip("[b")) for p in unlabeled) == 150 * 12  # "[1800b" blob sizes
    assert dumped[0][0] == "/mocap/lab1/frame"
    assert dumped[-1][0] == "/mocap/lab1/frame/end"


@pytest.mark.parametrize("preset", ["unity", "unreal"])
def test_a_y_up_capture_stands_upright_in_both_engines(preset: Any) -> None:
    # a person 1.7 m tall, standing in a right-handed Y-up capture (head +Y from the feet),
    # facing +Z; the same person in a Z-up capture stands along +Z and faces -Y
    y_up = np.array([[100.0, 0.0, 200.0], [100.0, 1700.0, 200.0], [100.0, 1000.0, 300.0]])
    z_up = np.stack([y_up[:, 0], -y_up[:, 2], y_up[:, 1]], axis=1)
    engine = convert_points(y_up, preset, up="y")
    np.testing.assert_allclose(engine, convert_points(z_up, preset, up="z"), rtol=1e-6)
    vertical = 1 if preset == "unity" else 2  # Unity: Y up; Unreal: Z up
    height = engine[1, vertical] - engine[0, vertical]
    assert height == pytest.approx(1.7 if preset == "unity" else 170.0)
    assert np.array_equal(convert_points(y_up, "raw", up="y"), y_up.astype(np.float32))
    with pytest.raises(ProtocolError, match="up must be one of"):
        convert_points(y_up, preset, up="x")
