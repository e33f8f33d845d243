"""Typed models of what an OpenAI-compatible endpoint answers (docs/trust-boundary.md#trust-boundary): a chat
completion, one chunk of a streamed one, and a token count.

Only the fields laenet reads are modelled, strictly (a string is a string, a count a non-negative integer
below :data:`MAX_TOKEN_COUNT`, no coercion); other keys are ignored.  :func:`parse_reply` turns a body that
does not fit into a :class:`ReplyError` with one plain-text line naming the first field at fault.
"""

from __future__ import annotations

from typing import Annotated, Any, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from laenet.design.sandbox.untrusted import plain_text

MAX_TOKEN_COUNT = 1 << 40  # a token count beyond this is no count
MAX_CHOICES = 1024
MAX_FINISH_CHARS = 64

TokenCount = Annotated[int, Field(ge=0, le=MAX_TOKEN_COUNT)]
Finish = Annotated[str, Field(max_length=MAX_FINISH_CHARS)]


class _Fields(BaseModel):
    model_config = ConfigDict(strict=True, extra="ignore", frozen=True)


class ReplyMessage(_Fields):
    content: str | None = None
    refusal: str | None = None

    def text(self) -> str:
        """The answer's text; a refusal (OpenAI's ``refusal`` field) is its text, so that it is rejected with it."""
        if self.content:
            return self.content
        return f"(the model refused: {self.refusal})" if self.refusal else ""


class ReplyChoice(_Fields):
    message: ReplyMessage
    finish_reason: Finish | None = None


class ReplyUsage(_Fields):
    prompt_tokens: TokenCount | None = None
    completion_tokens: TokenCount | None = None


class ChatReply(_Fields):
    """``POST /chat/completions`` without streaming."""

    choices: Annotated[list[ReplyChoice], Field(min_length=1, max_length=MAX_CHOICES)]
    usage: ReplyUsage | None = None


class StreamDelta(_Fields):
    content: str | None = None


class StreamChoice(_Fields):
    delta: StreamDelta | None = None
    finish_reason: Finish | None = None


class StreamChunk(_Fields):
    """One server-sent event of a streamed chat completion."""

    choices: Annotated[list[StreamChoice], Field(max_length=MAX_CHOICES)] = []


class TokenCountReply(_Fields):
    """llama-cpp-python's ``POST /extras/tokenize/count``."""

    count: TokenCount


class ReplyError(ValueError):
    """A body that is not of the modelled form; its message is one plain-text line."""


_M = TypeVar("_M", bound=BaseModel)


def parse_reply(model: type[_M], data: Any) -> _M:
    """``data`` (parsed JSON) as ``model``, or a :class:`ReplyError` naming the first field at fault."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(part) for part in first["loc"]) or "the body"
        got = repr(first.get("input"))
        raise ReplyError(
            plain_text(f"{where}: {first['msg']} (got {got[:60]}{'...' if len(got) > 60 else ''})", 200)
        ) from None
