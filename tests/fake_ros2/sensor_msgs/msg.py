"""Fake ``sensor_msgs.msg``: ``PointCloud2`` and ``PointField`` with rclpy's slots and setter checks."""

from __future__ import annotations

import array
from typing import Any

from std_msgs.msg import Header


class PointField:
    INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
    __slots__ = ("name", "offset", "datatype", "count")

    def __init__(self, name: str = "", offset: int = 0, datatype: int = 0, count: int = 0) -> None:
        self.name, self.offset, self.datatype, self.count = name, offset, datatype, count


class PointCloud2:
    __slots__ = ("_header", "height", "width", "fields", "is_bigendian", "point_step", "row_step", "_data", "is_dense")

    def __init__(self, **kwargs: Any) -> None:
        self.header = kwargs.pop("header", Header())
        self.data = kwargs.pop("data", array.array("B"))
        self.height = self.width = self.point_step = self.row_step = 0
        self.fields: list[PointField] = []
        self.is_bigendian = self.is_dense = False
        for k, v in kwargs.items():
            setattr(self, k, v)

    @property
    def header(self) -> Header:
        return self._header

    @header.setter
    def header(self, value: Header) -> None:
        assert isinstance(value, Header), "The 'header' field must be a sub message of type 'Header'"
        self._header = value

    @property
    def data(self) -> array.array:
        return self._data

    @data.setter
    def data(self, value: Any) -> None:  # rclpy's generated setter for uint8[]
        if isinstance(value, array.array):
            assert value.typecode == "B", "The 'data' array.array() must have the type code of 'B'"
            self._data = value
            return
        assert all(isinstance(v, int) and 0 <= v < 256 for v in value), \
            "The 'data' field must be a set or sequence and each value of type 'int' in [0, 255]"
        self._data = array.array("B", value)
