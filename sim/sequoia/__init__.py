"""A virtual Parrot Sequoia: a pyusb backend with real descriptors and a stateful PTP responder.

``usb.core.find(idVendor=0x19cf, idProduct=0x5039, backend=VirtualSequoia().backend)`` finds a device with
one still-image interface (bulk-IN, bulk-OUT, interrupt-IN) that speaks ISO 15740 bytes through the codec in
``device.ptp``, the only module of ours imported here. Behind it: a session, transaction ids, storages with
folders and files named as the real camera names them, five files per InitiateCapture with ObjectAdded
events carrying the capture's transaction id then CaptureComplete, the Parrot vendor operations with their
documented payloads, and device properties with descriptions. Its DeviceInfo is the one a real Sequoia
(firmware 1.2.0) reports (libgphoto2's ``parrot-sequoia.txt``).

Its files live in memory, or with ``card_dir`` also on disk (``internal/`` and ``sd/`` under it, loaded at
start), so they outlive the process as a real camera's memory and SD card outlive a power cut.
Timings default to instant; ``capture_latency_s`` and ``usb_mb_per_s`` make them realistic. Faults for the
hardware-in-the-loop tests: ``unplug``/``replug``, ``stall``, ``busy``, ``store_full``, ``corrupt_next``,
``drop_next_event``, ``hang_next``, ``inject``. The driver reaches it by URL, ``sim://sequoia?...``
(``sim.urls``).

One module a job: ``identity`` (what it reports), ``descriptors`` and ``backend`` (USB as pyusb sees it),
``endpoints`` (the transfers), ``operations`` (the PTP responder), ``card`` (storages and the card on disk),
``faults``, ``sources`` (image sources by name), ``camera`` (:class:`VirtualSequoia`, joining them).
"""

from __future__ import annotations

from sim.sequoia.backend import SequoiaBackend
from sim.sequoia.camera import VirtualSequoia, lookup
from sim.sequoia.descriptors import UsbLayout
from sim.sequoia.identity import (
    BANDS,
    DEFAULT_SERIAL,
    EVENTS,
    INTERNAL_STORAGE,
    OPERATIONS,
    PRODUCT_ID,
    PROPERTIES,
    PROPERTY_DESCRIPTIONS,
    PROPERTY_TABLE,
    SD_STORAGE,
    VENDOR_ID,
    device_info,
)
from sim.sequoia.sources import (
    IMAGE_SOURCES,
    FilesListener,
    ImageSource,
    default_image_source,
    image_source,
    small_source,
)

__all__ = [
    "BANDS", "DEFAULT_SERIAL", "EVENTS", "IMAGE_SOURCES", "INTERNAL_STORAGE", "OPERATIONS", "PRODUCT_ID",
    "PROPERTIES", "PROPERTY_DESCRIPTIONS", "PROPERTY_TABLE", "SD_STORAGE", "VENDOR_ID", "FilesListener",
    "ImageSource", "SequoiaBackend", "UsbLayout", "VirtualSequoia", "default_image_source", "device_info",
    "image_source", "lookup", "small_source",
]  # fmt: skip
