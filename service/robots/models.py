"""Robots and their configurations (the assembly at a given time)."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import ForeignKey, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.db import Base, Created, IntPk, UTCDateTime, utcnow


class RobotRecord(Base):
    __tablename__ = "robots"

    id: Mapped[IntPk]
    name: Mapped[str] = mapped_column(String(200), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    revision: Mapped[int] = mapped_column(Integer, default=1)
    created_at: Mapped[Created]
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class Configuration(Base):
    """One assembly of a robot. A reconfiguration is a new row.

    ``next_version`` is the per-configuration counter of model version numbers
    (locked with SELECT ... FOR UPDATE when a version is created).
    """

    __tablename__ = "configurations"

    id: Mapped[IntPk]
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id"), index=True)
    label: Mapped[str] = mapped_column(String(200), default="")
    source_kind: Mapped[str] = mapped_column(String(20))  # "dyad-model" | "module-assembly"
    source_json: Mapped[str] = mapped_column(Text)
    robot_json: Mapped[str] = mapped_column(Text)
    content_hash: Mapped[str] = mapped_column(String(64))
    n_legs: Mapped[int] = mapped_column(Integer)
    n_joints: Mapped[int] = mapped_column(Integer)
    valid_from: Mapped[Created]
    revision: Mapped[int] = mapped_column(Integer, default=1)
    next_version: Mapped[int] = mapped_column(Integer, default=1)
    created_at: Mapped[Created]
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
