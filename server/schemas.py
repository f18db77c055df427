"""Pydantic request/response models of the HTTP API (they make the OpenAPI schema)."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from denoiser.settings import DenoiserSettings

_TYPES = {"bool": bool, "int": int, "float": float}


def _settings_model() -> type[BaseModel]:
    """Every DenoiserSettings field, optional, with its [lo; hi] range and doc in the schema."""
    defs: dict[str, Any] = {}
    types = {f.name: f.type for f in fields(DenoiserSettings)}
    for name, default, rng, doc in DenoiserSettings.describe_fields():
        ann = types[name]  # a string under `from __future__ import annotations`
        typ = ann if isinstance(ann, type) else _TYPES.get(ann, type(default))
        kw: dict[str, Any] = {"description": f"{doc} Default {default!r}."}
        if rng is not None:
            kw["ge"], kw["le"] = rng
        defs[name] = (typ | None, Field(None, **kw))
    return create_model("Settings", __config__=ConfigDict(extra="forbid"), **defs)


SettingsIn = _settings_model()


class ErrorOut(BaseModel):
    error: str = Field(description="Machine-readable kind (also the label of svgf_errors_total).")
    detail: str = Field(description="What was wrong: names the field, channel or limit.")


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    width: int = Field(ge=1, description="Frame width in pixels (at most the server's max_width).")
    height: int = Field(ge=1, description="Frame height in pixels (at most the server's max_height).")
    settings: SettingsIn | None = Field(None, description="DenoiserSettings fields to override "
                                        "(unset fields keep the server's defaults).")
    preset: Literal["realtime", "quality"] = Field("realtime", description="realtime: the OpenCL SVGF pipeline. "
                                                   "quality: Intel OIDN per frame, then the OpenCL temporal "
                                                   "stabiliser (the server needs pyoidn; about 10x the time).")


class SessionOut(BaseModel):
    id: str = Field(description="Unguessable session id; usable only with the token that created it.")
    width: int
    height: int
    frames: int = Field(description="Frames denoised in this session.")
    last_index: int | None = Field(description="frame_index of the last denoised frame (None: none since "
                                   "creation or reset).")
    next_index: int = Field(description="Smallest frame_index the next frame may have without reset=true.")
    resets: int = Field(description="History resets (explicit, reset=true, or after a device error).")
    device_errors: int
    memory_bytes: int = Field(description="Device memory held by this session's history and scratch.")
    idle_s: float = Field(description="Seconds since the last request touched the session.")
    ttl_s: float = Field(description="Idle seconds after which the session is evicted.")
    created: float = Field(description="Creation time, Unix seconds.")
    settings: dict[str, Any] = Field(description="The DenoiserSettings in effect.")
    preset: str = Field("realtime", description="realtime or quality (see POST /v1/sessions).")


class DeviceOut(BaseModel):
    spec: str
    platform: str
    name: str
    kind: str
    version: str
    compute_units: int
    global_mem_bytes: int
    selected: bool


class HealthOut(BaseModel):
    status: str


class ReadyOut(BaseModel):
    status: str
    device: str
    sessions: int
