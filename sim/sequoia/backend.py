"""The pyusb backend of a virtual Sequoia: enumeration, descriptors and transfers, handed to its endpoints."""

from __future__ import annotations

from typing import Any

import usb.backend

from sim.sequoia.descriptors import Desc, device_descriptor, endpoint_descriptors, usb_error
from sim.sequoia.endpoints import UsbEndpoints


class _DevId:
    def __init__(self, address: int) -> None:
        self.address = address


class _Handle:
    def __init__(self, address: int) -> None:
        self.address = address


class SequoiaBackend(usb.backend.IBackend):
    """pyusb ``IBackend`` over one ``VirtualSequoia``: enumeration, descriptors and transfers."""

    def __init__(self, camera: UsbEndpoints) -> None:
        super().__init__()
        self.camera = camera

    def enumerate_devices(self) -> Any:
        cam = self.camera
        if cam._connected:
            yield _DevId(cam._address)

    def get_parent(self, dev: Any) -> None:
        return None

    def get_device_descriptor(self, dev: Any) -> Desc:
        return device_descriptor(self.camera.layout, dev.address)

    def get_configuration_descriptor(self, dev: Any, config: int) -> Desc:
        if config != 0:
            raise IndexError(config)
        return Desc(
            bLength=9, bDescriptorType=2, wTotalLength=39, bNumInterfaces=1, bConfigurationValue=1,
            iConfiguration=0, bmAttributes=0xC0, bMaxPower=250, extra_descriptors=[],
        )  # fmt: skip

    def get_interface_descriptor(self, dev: Any, intf: int, alt: int, config: int) -> Desc:
        if config != 0 or intf != 0 or alt != 0:
            raise IndexError((intf, alt, config))
        return Desc(
            bLength=9, bDescriptorType=4, bInterfaceNumber=self.camera.layout.interface, bAlternateSetting=0,
            bNumEndpoints=3, bInterfaceClass=6, bInterfaceSubClass=1, bInterfaceProtocol=1, iInterface=0,
            extra_descriptors=[],
        )  # fmt: skip

    def get_endpoint_descriptor(self, dev: Any, ep: int, intf: int, alt: int, config: int) -> Desc:
        eps = endpoint_descriptors(self.camera.layout)
        if config != 0 or intf != 0 or alt != 0 or not 0 <= ep < len(eps):
            raise IndexError((ep, intf, alt, config))
        return eps[ep]

    def open_device(self, dev: Any) -> _Handle:
        with self.camera._cond:
            if not self.camera._connected or dev.address != self.camera._address:
                raise usb_error(-4)
            return _Handle(dev.address)

    def close_device(self, dev_handle: Any) -> None:
        with self.camera._cond:
            self.camera._cond.notify_all()

    def set_configuration(self, dev_handle: Any, config_value: int) -> None:
        self.camera._check(dev_handle)
        if config_value != 1:
            raise usb_error(-9)

    def get_configuration(self, dev_handle: Any) -> int:
        self.camera._check(dev_handle)
        return 1

    def set_interface_altsetting(self, dev_handle: Any, intf: int, altsetting: int) -> None:
        self.camera._check(dev_handle)
        if altsetting != 0:
            raise usb_error(-9)

    def claim_interface(self, dev_handle: Any, intf: int) -> None:
        with self.camera._cond:
            self.camera._check(dev_handle)
            self.camera._claimed = True

    def release_interface(self, dev_handle: Any, intf: int) -> None:
        with self.camera._cond:
            self.camera._claimed = False
            self.camera._cond.notify_all()  # wakes a reader blocked on the interrupt endpoint

    def bulk_write(self, dev_handle: Any, ep: int, intf: int, data: Any, timeout: int) -> int:
        return self.camera._bulk_write(dev_handle, ep, data)

    def bulk_read(self, dev_handle: Any, ep: int, intf: int, buff: Any, timeout: int) -> int:
        return self.camera._bulk_read(dev_handle, ep, buff, timeout)

    def intr_read(self, dev_handle: Any, ep: int, intf: int, buff: Any, timeout: int) -> int:
        return self.camera._intr_read(dev_handle, ep, buff, timeout)

    def ctrl_transfer(
        self,
        dev_handle: Any,
        bmRequestType: int,
        bRequest: int,
        wValue: int,
        wIndex: int,
        data: Any,
        timeout: int,
    ) -> int:
        return self.camera._ctrl(dev_handle, bmRequestType, bRequest, wValue, wIndex, data)

    def clear_halt(self, dev_handle: Any, ep: int) -> None:
        with self.camera._cond:
            self.camera._check(dev_handle)
            self.camera._halted.discard(ep)
            self.camera._cond.notify_all()

    def reset_device(self, dev_handle: Any) -> None:
        with self.camera._cond:
            self.camera._check(dev_handle)
            self.camera._reset_transport()

    def is_kernel_driver_active(self, dev_handle: Any, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: Any, intf: int) -> None:
        return None

    def attach_kernel_driver(self, dev_handle: Any, intf: int) -> None:
        return None

