"""Each fault gives a clear error or a recovery, and no half-written file is ever taken for a whole one."""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path

import pytest

from device import ptp
from device.errors import (
    CameraBusy,
    DeviceDisconnected,
    DeviceError,
    DeviceStalled,
    DeviceTimeout,
    ProtocolError,
    StoreFull,
)
from tests.hil_mocks import sequoia as hil

CHUNK = 16 * 1024
SOURCE = hil.sized_source(rgb_bytes=100_000, band_bytes=40_000)  # the RGB file takes 7 chunks


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def test_unplug_mid_command_then_reconnect() -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        hil.unplug_mid_command(vs, ptp.OperationCode.InitiateCapture)
        with pytest.raises(DeviceDisconnected):
            cam.capture(timeout=2)
        assert not cam.connected
        hil.replug_later(vs, 0.1)
        cam.reconnect(timeout_s=5)
        assert len(cam.capture(timeout=2).handles) == 5


def test_unplug_mid_download_leaves_a_part_that_a_later_call_resumes(tmp_path: Path) -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        shot = cam.capture(timeout=2)
        handle, info = shot.handles[0], shot.objects[0]
        dest = tmp_path / info.filename
        part = tmp_path / (info.filename + ".part")
        hil.unplug_mid_download(vs, after_bytes=3 * CHUNK + 5000)
        seen: list[int] = []
        with pytest.raises(DeviceDisconnected):
            cam.download(handle, dest, progress=lambda done, total: seen.append(done))
        assert not dest.exists() and part.exists()
        held = part.stat().st_size
        assert held == 3 * CHUNK == seen[-1]  # whole answered chunks only
        truth = vs.file_bytes(info.filename)
        assert part.read_bytes() == truth[:held]
        vs.replug()
        cam.reconnect(timeout_s=2)
        got = cam.download(handle, dest)
        assert got.resumed_from == held and got.sha256 == _sha(truth) and dest.read_bytes() == truth
        assert not part.exists()


def test_a_stale_part_of_another_file_is_not_trusted(tmp_path: Path) -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        shot = cam.capture(timeout=2)
        dest = tmp_path / shot.objects[0].filename
        (tmp_path / (dest.name + ".part")).write_bytes(b"not these bytes" * 3000)
        got = cam.download(shot.handles[0], dest)
        assert got.resumed_from == 0 and got.sha256 == _sha(vs.file_bytes(dest.name))


def test_explicit_offset_and_bad_offsets(tmp_path: Path) -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        shot = cam.capture(timeout=2)
        dest = tmp_path / shot.objects[1].filename
        truth = vs.file_bytes(dest.name)
        (tmp_path / (dest.name + ".part")).write_bytes(truth[:30_000])
        with pytest.raises(ValueError, match="holds 30000"):
            cam.download(shot.handles[1], dest, offset=30_001)
        got = cam.download(shot.handles[1], dest, offset=10_000)
        assert got.resumed_from == 10_000 and dest.read_bytes() == truth
        with pytest.raises(ValueError, match="folder"):
            folder = next(h for h in cam.object_handles() if cam.object_info(h).is_folder)
            cam.download(folder, tmp_path / "DCIM")


def test_stall_mid_download_is_retried(tmp_path: Path) -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        shot = cam.capture(timeout=2)
        hil.stall_bulk_in(vs, operation=ptp.OperationCode.GetPartialObject)
        got = cam.download(shot.handles[0], tmp_path / shot.objects[0].filename)
        assert got.sha256 == _sha(vs.file_bytes(shot.objects[0].filename))


def test_repeated_stalls_reset_the_device_then_succeed(tmp_path: Path) -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        shot = cam.capture(timeout=2)
        for _ in range(2):
            hil.stall_bulk_in(vs, operation=ptp.OperationCode.GetPartialObject)
        got = cam.download(shot.handles[0], tmp_path / shot.objects[0].filename)
        assert got.sha256 == _sha(vs.file_bytes(shot.objects[0].filename))
        resets = [op for op, _tid, _p in vs.commands if op == ptp.OperationCode.OpenSession]
        assert len(resets) == 2  # the first open, then the reopen after the device reset


def test_stalls_beyond_the_retries_are_reported(tmp_path: Path) -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        shot = cam.capture(timeout=2)
        for _ in range(3):
            hil.stall_bulk_in(vs, operation=ptp.OperationCode.GetPartialObject)
        dest = tmp_path / shot.objects[0].filename
        with pytest.raises(DeviceStalled):
            cam.download(shot.handles[0], dest, retries=2)
        assert not dest.exists() and (tmp_path / (dest.name + ".part")).stat().st_size == 0
        assert cam.download(shot.handles[0], dest).sha256 == _sha(vs.file_bytes(dest.name))


@pytest.mark.parametrize("kind", ["header", "length", "tid", "truncate"])
def test_corrupt_chunk_is_retried(tmp_path: Path, kind: str) -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        shot = cam.capture(timeout=2)
        cam.object_info(shot.handles[0])
        hil.corrupt_next_container(vs, kind)
        got = cam.download(shot.handles[0], tmp_path / shot.objects[0].filename)
        assert got.sha256 == _sha(vs.file_bytes(shot.objects[0].filename))


def test_corruption_without_retries_keeps_only_verified_bytes(tmp_path: Path) -> None:
    with hil.virtual_camera(image_source=SOURCE, chunk_size=CHUNK) as (vs, cam):
        shot = cam.capture(timeout=2)
        dest = tmp_path / shot.objects[0].filename

        def corrupt_after_two(done: int, total: int) -> None:
            if done == 2 * CHUNK:
                hil.truncate_next_container(vs)

        with pytest.raises(ProtocolError, match="truncated"):
            cam.download(shot.handles[0], dest, progress=corrupt_after_two, retries=0)
        part = tmp_path / (dest.name + ".part")
        assert not dest.exists() and part.read_bytes() == vs.file_bytes(dest.name)[: 2 * CHUNK]


def test_wrong_expected_hash_removes_the_part(tmp_path: Path) -> None:
    with hil.virtual_camera(image_source=SOURCE) as (_vs, cam):
        shot = cam.capture(timeout=2)
        dest = tmp_path / shot.objects[2].filename
        with pytest.raises(ProtocolError, match="differs from the expected"):
            cam.download(shot.handles[2], dest, expected_sha256="0" * 64)
        assert not dest.exists() and not (tmp_path / (dest.name + ".part")).exists()


def test_busy_answers_are_retried_then_reported() -> None:
    with hil.virtual_camera() as (vs, cam):
        hil.busy(vs, 3)
        assert len(cam.capture(timeout=5).handles) == 5
        hil.busy(vs, 10_000)
        with pytest.raises(CameraBusy):
            cam.capture(timeout=0.3)


@pytest.mark.parametrize("event", [False, True])
def test_store_full_is_fatal_and_clear(event: bool) -> None:
    with hil.virtual_camera() as (vs, cam):
        hil.store_full(vs, event=event)
        with pytest.raises(StoreFull):
            cam.capture(timeout=2)
        with pytest.raises(StoreFull):
            cam.capture(timeout=2)


@pytest.mark.parametrize("code", [ptp.EventCode.ObjectAdded, ptp.EventCode.CaptureComplete])
def test_a_lost_event_is_recovered_from_the_object_list(code: int) -> None:
    with hil.virtual_camera() as (vs, cam):
        cam.capture(timeout=2)  # folders exist: the next capture's first event is a file's
        hil.drop_next_event(vs, code)
        shot = cam.capture(timeout=3)
        assert len(shot.handles) == 5 and shot.complete_event == (code != ptp.EventCode.CaptureComplete)
        assert len({o.filename.split("_")[3] for o in shot.objects}) == 1


def test_a_missing_file_is_a_clear_timeout() -> None:
    with (
        hil.virtual_camera(image_source=hil.missing_band_source("NIR")) as (_vs, cam),
        pytest.raises(DeviceTimeout, match="4 of 5 files"),
    ):
        cam.capture(timeout=1)


def test_hung_camera_times_out_then_answers_again() -> None:
    with hil.virtual_camera(timeout_s=0.3) as (vs, cam):
        vs.hang_next()
        with pytest.raises(DeviceTimeout):
            cam.sunshine()
        assert len(cam.sunshine()) == 8


def test_unplug_mid_capture_wait() -> None:
    with hil.virtual_camera(capture_latency_s=1.0) as (vs, cam):
        threading.Timer(0.2, vs.unplug).start()
        with pytest.raises(DeviceError):
            cam.capture(timeout=5)
        assert not cam.connected
