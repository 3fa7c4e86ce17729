"""The virtual Sequoia's PTP responder: commands from bulk-OUT, the ~30 operations of a Sequoia (standard,
property and Parrot vendor ones with their documented payloads), answers queued on bulk-IN."""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import device.ptp as ptp
from sim.sequoia.identity import HOST_DATA_OPS
from sim.sequoia.state import CameraState

logger = logging.getLogger(__name__)
R = ptp.ResponseCode


class PtpOperations(CameraState):
    """Containers in, answers out; one ``_op_*`` method per operation (``_HANDLERS``)."""

    def _on_container(self, raw: bytes) -> None:
        try:
            c = ptp.decode_container(raw)
        except ptp.ProtocolError as err:
            logger.warning("virtual Sequoia: bad container from the host: %s", err)
            self._queue_in(ptp.response(R.GeneralError, 0))
            return
        if self._awaiting_data is not None:
            op, tid, params = self._awaiting_data
            self._awaiting_data = None
            if c.type != ptp.ContainerType.DATA or c.transaction_id != tid:
                self._queue_in(ptp.response(R.IncompleteTransfer, tid))
                if c.type == ptp.ContainerType.COMMAND:
                    self._on_container(raw)
                return
            self._respond(op, tid, params, c.payload)
            return
        if c.type != ptp.ContainerType.COMMAND:
            logger.warning(
                "virtual Sequoia: %s container where a command belongs", ptp.ContainerType(c.type).name
            )
            return
        self.commands.append((c.code, c.transaction_id, c.params))
        if c.code == self._unplug_on:
            self._unplug_on = None
            if self._unplug_after_armed is None:
                self._disconnect()
                return
            self._unplug_after, self._unplug_after_armed = self._unplug_after_armed, None
        for i, (op, ep) in enumerate(self._stall_on):
            if op == c.code:
                del self._stall_on[i]
                self._halted.add(ep)
                break
        if self._hang:
            self._hang -= 1
            logger.info("virtual Sequoia hangs on %s", ptp.code_name(c.code))
            return
        if c.code in HOST_DATA_OPS:
            self._awaiting_data = (c.code, c.transaction_id, c.params)
            return
        self._respond(c.code, c.transaction_id, c.params, None)

    def _respond(self, op: int, tid: int, params: tuple[int, ...], data: bytes | None) -> None:
        for i, (busy_op, n) in enumerate(self._busy):
            if busy_op in (None, op) and op not in (
                ptp.OperationCode.GetDeviceInfo,
                ptp.OperationCode.OpenSession,
            ):
                self._busy[i] = (busy_op, n - 1)
                if n <= 1:
                    del self._busy[i]
                self._queue_in(ptp.response(R.DeviceBusy, tid))
                return
        try:
            code, rparams, payload = self._execute(op, tid, params, data)
        except ptp.ProtocolError as err:  # a host dataset we cannot read
            logger.warning("virtual Sequoia: %s: %s", ptp.code_name(op), err)
            code, rparams, payload = R.InvalidParameter, (), None
        if payload is not None:
            segs = payload if isinstance(payload, list) else [payload]
            size = sum(len(s) for s in segs)
            self._queue_in(ptp.data_header(op, tid, size), *segs)
        self._queue_in(ptp.response(code, tid, *rparams))
        if op == ptp.OperationCode.PowerDown and code == R.OK:
            self._power_down = True

    def _execute(
        self, op: int, tid: int, params: tuple[int, ...], data: bytes | None
    ) -> tuple[int, tuple[int, ...], bytes | list[memoryview] | None]:
        P = ptp.OperationCode
        p = list(params) + [0] * 5
        self._advance()
        if op == P.GetDeviceInfo:
            return R.OK, (), self._info_bytes
        if op == P.OpenSession:
            if p[0] == 0:
                return R.InvalidParameter, (), None
            if self._session is not None:
                return R.SessionAlreadyOpen, (self._session,), None
            self._session = p[0]
            return R.OK, (), None
        if self._session is None:
            return R.SessionNotOpen, (), None
        handler = _HANDLERS.get(op)
        if handler is None:
            logger.info("virtual Sequoia: %s not implemented", ptp.code_name(op))
            return R.OperationNotSupported, (), None
        return getattr(self, handler)(tid, p, data)  # type: ignore[no-any-return]

    # standard operations

    def _op_close_session(self, tid: int, p: list[int], data: bytes | None) -> Any:
        self._session = None
        return R.OK, (), None

    def _op_storage_ids(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), ptp.pack_array("I", list(self.storages))

    def _op_storage_info(self, tid: int, p: list[int], data: bytes | None) -> Any:
        st = self.storages.get(p[0])
        if st is None:
            return R.InvalidStorageID, (), None
        return R.OK, (), st.info().encode()

    def _op_num_objects(self, tid: int, p: list[int], data: bytes | None) -> Any:
        sel = self._select(p[0], p[1], p[2])
        return (sel, (), None) if isinstance(sel, int) else (R.OK, (len(sel),), None)

    def _op_object_handles(self, tid: int, p: list[int], data: bytes | None) -> Any:
        sel = self._select(p[0], p[1], p[2])
        return (sel, (), None) if isinstance(sel, int) else (R.OK, (), ptp.pack_array("I", sel))

    def _op_object_info(self, tid: int, p: list[int], data: bytes | None) -> Any:
        o = self.objects.get(p[0])
        if o is None:
            return R.InvalidObjectHandle, (), None
        return R.OK, (), o.info().encode()

    def _op_object(self, tid: int, p: list[int], data: bytes | None) -> Any:
        o = self.objects.get(p[0])
        if o is None or o.association:
            return R.InvalidObjectHandle, (), None
        return R.OK, (), [memoryview(o.data)]

    def _op_partial_object(self, tid: int, p: list[int], data: bytes | None) -> Any:
        o = self.objects.get(p[0])
        if o is None or o.association:
            return R.InvalidObjectHandle, (), None
        offset, count = p[1], p[2]
        if offset > len(o.data):
            return R.InvalidParameter, (), None
        view = memoryview(o.data)[offset : offset + count]
        return R.OK, (len(view),), [view]

    def _op_thumb(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if p[0] not in self.objects:
            return R.InvalidObjectHandle, (), None
        return R.NoThumbnailPresent, (), None

    def _op_delete(self, tid: int, p: list[int], data: bytes | None) -> Any:
        targets = list(self.objects) if p[0] == 0xFFFFFFFF else [p[0]]
        if p[0] != 0xFFFFFFFF and p[0] not in self.objects:
            return R.InvalidObjectHandle, (), None
        for h in targets:
            self._remove(h)
        return R.OK, (), None

    def _op_format(self, tid: int, p: list[int], data: bytes | None) -> Any:
        st = self.storages.get(p[0])
        if st is None:
            return R.InvalidStorageID, (), None
        for h in list(st.handles):
            self._remove(h)
        st.sets = st.subs = st.counter = 0
        return R.OK, (), None

    def _op_power_down(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), None  # _respond powers down once the answer is read

    def _op_terminate_capture(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.CaptureAlreadyTerminated, (), None

    # properties

    def _prop(self, code: int) -> ptp.DevicePropDesc | None:
        desc = self._props.get(code)
        if desc is not None and code == ptp.PropertyCode.DateTime:
            desc = replace(desc, current=ptp.format_datetime(self.now()))
        return desc

    def _op_prop_desc(self, tid: int, p: list[int], data: bytes | None) -> Any:
        desc = self._prop(p[0])
        return (R.DevicePropNotSupported, (), None) if desc is None else (R.OK, (), desc.encode())

    def _op_prop_value(self, tid: int, p: list[int], data: bytes | None) -> Any:
        desc = self._prop(p[0])
        if desc is None:
            return R.DevicePropNotSupported, (), None
        return R.OK, (), ptp.pack_value(desc.datatype, desc.current)

    def _op_set_prop(self, tid: int, p: list[int], data: bytes | None) -> Any:
        desc = self._props.get(p[0])
        if desc is None:
            return R.DevicePropNotSupported, (), None
        if not desc.writable:
            return R.AccessDenied, (), None
        reader = ptp.Reader(data or b"", what="property value")
        value = reader.value(desc.datatype)
        if reader.remaining():
            return R.InvalidDevicePropFormat, (), None
        if not desc.allows(value):
            return R.InvalidDevicePropValue, (), None
        if p[0] == ptp.PropertyCode.DateTime:
            try:
                when = ptp.parse_datetime(value)
            except ptp.ProtocolError:
                return R.InvalidDevicePropValue, (), None
            if when is None:
                return R.InvalidDevicePropValue, (), None
            self._clock = (when, time.monotonic())
            return R.OK, (), None
        self._props[p[0]] = replace(desc, current=value)
        return R.OK, (), None

    def _op_reset_prop(self, tid: int, p: list[int], data: bytes | None) -> Any:
        codes = list(self._props) if p[0] == 0xFFFFFFFF else [p[0]]
        for code in codes:
            desc = self._props.get(code)
            if desc is None:
                return R.DevicePropNotSupported, (), None
            self._props[code] = replace(desc, current=desc.factory_default)
        return R.OK, (), None

    # Parrot vendor operations

    def _op_sunshine(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if self.sunshine_source is not None:
            values = [int(v) for v in self.sunshine_source(self.now())]
        else:
            t = self.now().timestamp()
            wobble = 1.0 + 0.01 * ((int(t * 5) % 7) - 3) / 3
            base = (1520, 1210, 1730, 1980, 1490, 1180, 1700, 1950)
            values = [round(v * wobble) for v in base]
        return R.OK, (), ptp.pack_array("I", values)

    def _op_temperatures(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), ptp.pack_array("i", self.temperatures_mc)

    def _imu_ok(self, p: list[int]) -> bool:
        return p[0] in (0, 1)  # body and auxiliary (sunshine sensor) IMUs

    def _angles_udeg(self) -> list[int]:
        return [round(a * 1e6) for a in self.attitude]

    def _op_angles(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if not self._imu_ok(p):
            return R.InvalidParameter, (), None
        return R.OK, (), ptp.pack_array("i", self._angles_udeg())

    def _op_gps(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), ptp.pack_array("i", ptp.encode_gps(*self.position))

    def _imu_answer(self, p: list[int], values: Sequence[int]) -> Any:
        return (R.OK, (), ptp.pack_array("i", values)) if self._imu_ok(p) else (R.InvalidParameter, (), None)

    def _op_gyro(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return self._imu_answer(p, self.gyro_urad_s)

    def _op_accel(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return self._imu_answer(p, self.accel_um_s2)

    def _op_magneto(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return self._imu_answer(p, self.magneto_nt)

    def _op_imu(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return self._imu_answer(p, [*self.gyro_urad_s, *self.accel_um_s2, *self.magneto_nt, *self._angles_udeg()])

    def _op_status(self, tid: int, p: list[int], data: bytes | None) -> Any:
        bits = self.status_bits | (ptp.ParrotStatus.SnapshotRequested if self._pending else 0)
        return R.OK, (), struct.pack("<I", int(bits))

    def _op_ok(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), None

    def _op_magneto_status(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), struct.pack("<I", 1)  # CalibrationOk

    def _op_geotag(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if not self.info.supports(ptp.OperationCode.SetGeotag):
            return R.OperationNotSupported, (), None
        self.geotags.append(ptp.Geotag.decode(data or b""))
        return R.OK, (), None



_P = ptp.OperationCode
# operation -> the method that answers it (InitiateCapture's is the camera's own: it makes the files)
_HANDLERS: dict[int, str] = {
    _P.CloseSession: "_op_close_session",
    _P.GetStorageIDs: "_op_storage_ids",
    _P.GetStorageInfo: "_op_storage_info",
    _P.GetNumObjects: "_op_num_objects",
    _P.GetObjectHandles: "_op_object_handles",
    _P.GetObjectInfo: "_op_object_info",
    _P.GetObject: "_op_object",
    _P.GetThumb: "_op_thumb",
    _P.DeleteObject: "_op_delete",
    _P.InitiateCapture: "_op_initiate_capture",
    _P.FormatStore: "_op_format",
    _P.PowerDown: "_op_power_down",
    _P.GetDevicePropDesc: "_op_prop_desc",
    _P.GetDevicePropValue: "_op_prop_value",
    _P.SetDevicePropValue: "_op_set_prop",
    _P.ResetDevicePropValue: "_op_reset_prop",
    _P.TerminateOpenCapture: "_op_terminate_capture",
    _P.GetPartialObject: "_op_partial_object",
    _P.GetSunshineValues: "_op_sunshine",
    _P.GetTemperatureValues: "_op_temperatures",
    _P.GetAngleValues: "_op_angles",
    _P.GetGpsValues: "_op_gps",
    _P.GetGyroscopeValues: "_op_gyro",
    _P.GetAccelerometerValues: "_op_accel",
    _P.GetMagnetometerValues: "_op_magneto",
    _P.GetImuValues: "_op_imu",
    _P.GetStatusMask: "_op_status",
    _P.EjectStorage: "_op_ok",
    _P.StartMagnetoCalib: "_op_ok",
    _P.StopMagnetoCalib: "_op_ok",
    _P.MagnetoCalibStatus: "_op_magneto_status",
    _P.SetGeotag: "_op_geotag",
}
