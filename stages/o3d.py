"""open3d, importable on a machine without Debian's libusb.

open3d's wheel links ``libusb-1.0.so.0``, which a fresh machine lacks (DESIGN.md,
"Other facts measured here"). The PyPI package ``libusb-package`` ships that library;
loading it with ``RTLD_GLOBAL`` before open3d satisfies the dependency by soname, so no
root and no system package is needed. Every module of the project imports open3d as::

    from stages.o3d import o3d
"""

from __future__ import annotations

import ctypes
import ctypes.util


def _preload_libusb() -> None:
    if ctypes.util.find_library("usb-1.0"):
        return
    import libusb_package

    path = libusb_package.get_library_path()
    if path is None:
        raise ImportError("libusb-package has no libusb-1.0 for this platform; install Debian's libusb-1.0-0")
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_preload_libusb()

import open3d as o3d  # noqa: E402

__all__ = ["o3d"]
