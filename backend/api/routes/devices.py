"""/devices: the device profiles (read-only, from therapy.devices)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from backend.api.deps import CurrentUser
from backend.api.devices import check_device, device_names, device_view
from backend.api.errors import error_responses
from backend.schemas.devices import DeviceOut

router = APIRouter(prefix="/devices", tags=["devices"], responses=error_responses(401))


@router.get("", response_model=list[DeviceOut])
def list_devices(user: CurrentUser) -> list[DeviceOut]:
    return [device_view(n) for n in device_names()]


@router.get("/{name}", response_model=DeviceOut, responses=error_responses(404))
def read_device(
    name: Annotated[str, Path(max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")], user: CurrentUser
) -> DeviceOut:
    try:
        check_device(name)
    except ValueError as exc:
        raise LookupError(f"device {name!r} not found") from exc
    return device_view(name)
