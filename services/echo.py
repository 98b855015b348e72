"""`echo`: the demo service that exercises the framework end to end.

It takes :class:`EchoText` messages on ``input`` (default ``octodiff/<fleet>/<scope>/echo/in``)
and republishes them on ``output`` (``.../echo/out``) with the live parameter ``prefix``
prepended; ``enabled = false`` stops the echo (messages are still received and counted).

    octodiff run echo --fleet f1 --robot r1
    octodiff param set r1 echo prefix='">> "' --fleet f1
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.codec import Message
from octodiff.services.base import Service, ServiceSettings

__all__ = ["EchoParams", "EchoService", "EchoSettings", "EchoText"]


class EchoText(Message):
    """A line of text with a sequence number (the echo service's only message)."""

    SCHEMA: ClassVar[str] = "octodiff.EchoText"
    VERSION: ClassVar[int] = 1

    text: str = Field(max_length=65536)
    seq: int = 0
    stamp: float = 0.0


class EchoParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    prefix: str = Field("", max_length=256)
    enabled: bool = True


class EchoSettings(ServiceSettings):
    #: Keys to listen on and to publish on: relative to the scope, or absolute
    #: (``octodiff/...``).
    input: str = "echo/in"
    output: str = "echo/out"


class EchoService(Service[EchoSettings, EchoParams]):
    name = "echo"
    Settings = EchoSettings
    Params = EchoParams
    scope_kind = "any"

    def setup(self) -> None:
        self.output_key = self.resolve_key(self.settings.output)
        self.input_key = self.resolve_key(self.settings.input)
        self.declare_publisher(self.output_key)
        self.subscribe(self.input_key, EchoText, self.on_text)

    def on_text(self, msg: EchoText, key: str) -> None:
        p = self.params
        if not p.enabled:
            return
        self.publish(self.output_key, EchoText(text=p.prefix + msg.text, seq=msg.seq,
                                               stamp=msg.stamp))
