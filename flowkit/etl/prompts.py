"""Frame-0 annotator prompts: where the object and each tool's jaw are, in RAW left-image pixels.

``prompts.json`` (``schemas/prompts.schema.json``, which :func:`load_prompts` validates against; one per
episode, next to the recording)::

    {"format": "flowkit.prompts", "version": 1, "frame": 0,
     "object": {"points": [[u, v], ...], "box": [u0, v0, u1, v1], "negative_points": [[u, v], ...]},
     "tools": [{"name": "psm1", "jaw_tips": [[u, v], [u, v]], "jaw_base": [u, v]}, ...]}

``object.points`` (at least one) are positive clicks on the object; ``box`` (optional) encloses it;
``negative_points`` (optional) are clicks on the background. Each tool gives the two jaw-branch tips and
the jaw base (the clevis / joint where the branches meet). Coordinates are RAW (distorted, unrectified)
left-image pixels, pixel centres at integers; :meth:`Prompts.to_rectified` maps them into the rectified
left image the stages work in. Only ``frame: 0`` is supported: every stage starts at the first frame.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.errors import InputError
from flowkit.schemas import schema_problem

PROMPTS_FORMAT = "flowkit.prompts"
PROMPTS_VERSION = 1

UV = tuple[float, float]


class PromptWarning(UserWarning):
    """A prompt flowkit changed to use it (an object box clipped to the image); the message names the
    file, the episode, the prompt and the change."""


MAX_OBJECT_FRACTION = 0.5
"""Largest share of the image the frame-0 object mask may cover: a manipulated object (needle, tissue
flap, gauze) fills far less of an endoscope's view; more means the clicks were on the background."""

_EXAMPLE = (
    '{"format": "flowkit.prompts", "version": 1, "frame": 0, "object": {"points": [[u, v]]}, '
    '"tools": [{"name": "psm1", "jaw_tips": [[u, v], [u, v]], "jaw_base": [u, v]}]}'
)


@dataclass(frozen=True, kw_only=True)
class ObjectPrompt:
    """Prompt of the manipulated object in the prompt frame.

    ``points``: positive clicks, (u, v) pixels. ``box``: optional ``(u0, v0, u1, v1)`` pixels, u0 < u1,
    v0 < v1. ``negative_points``: background clicks, (u, v) pixels.
    """

    points: tuple[UV, ...]
    box: tuple[float, float, float, float] | None = None
    negative_points: tuple[UV, ...] = ()

    def points_array(self) -> np.ndarray:
        """(P, 2) float64 positive clicks, pixels."""
        return np.asarray(self.points, dtype=np.float64).reshape(-1, 2)

    def negative_array(self) -> np.ndarray:
        """(P', 2) float64 negative clicks, pixels."""
        return np.asarray(self.negative_points, dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True, kw_only=True)
class ToolPrompt:
    """Prompt of one tool's jaw: ``jaw_tips`` (tip of branch 1, tip of branch 2) and ``jaw_base``, pixels."""

    name: str
    jaw_tips: tuple[UV, UV]
    jaw_base: UV

    def keypoints(self) -> np.ndarray:
        """(3, 2) float64 jaw keypoints in flowkit's order: tip 1, tip 2, base; pixels."""
        return np.asarray([*self.jaw_tips, self.jaw_base], dtype=np.float64)


@dataclass(frozen=True, kw_only=True)
class Prompts:
    """All prompts of one episode. ``space`` says which image the pixels refer to: ``"raw"`` or
    ``"rectified"`` (left camera in both cases). ``source`` names the file for error messages."""

    object: ObjectPrompt
    tools: tuple[ToolPrompt, ...] = ()
    frame: int = 0
    space: str = "raw"
    source: str = "<memory>"
    episode: str = "<unknown>"

    @property
    def tool_names(self) -> tuple[str, ...]:
        """Tool names in prompt order; tool ``i`` is bit ``i`` of the masks stage's ``tool_mask``."""
        return tuple(t.name for t in self.tools)

    def check_inside(self, width: int, height: int) -> None:
        """Raise :class:`InputError` unless every prompt pixel lies inside a ``width x height`` image.

        The image spans ``[-0.5, width - 0.5] x [-0.5, height - 0.5]`` (pixel centres at integers). The
        object box is the exception: one that crosses the border only warns (:class:`PromptWarning`, the
        stages use it clipped, see :meth:`clipped_to`); one wholly outside is refused.
        """
        def check(what: str, uv: np.ndarray) -> None:
            for u, v in np.asarray(uv, dtype=np.float64).reshape(-1, 2):
                if not (-0.5 <= u <= width - 0.5 and -0.5 <= v <= height - 0.5):
                    raise InputError(
                        f"{self.source} (episode {self.episode}): {what} ({u:g}, {v:g}) is outside the "
                        f"{width}x{height} {self.space} left image; give (u, v) pixels of the left image "
                        f"at frame {self.frame} (u in [0, {width - 1}], v in [0, {height - 1}])"
                    )

        check("object.points", self.object.points_array())
        check("object.negative_points", self.object.negative_array())
        if self.object.box is not None:
            _, message = self.clipped_to(width, height)  # raises when the box lies wholly outside
            if message:
                warnings.warn(message, PromptWarning, stacklevel=2)
        for i, tool in enumerate(self.tools):
            check(f"tools[{i}] ({tool.name}) jaw keypoints", tool.keypoints())

    def clipped_to(self, width: int, height: int) -> tuple[Prompts, str | None]:
        """These prompts with ``object.box`` clipped to a ``width x height`` image, and a warning naming the
        file, the episode, the box and the clip (None when the box is inside or absent).

        Pixel centres of the image run over ``[0, width - 1] x [0, height - 1]``; the box is clipped to
        that. A box that keeps less than one pixel of the image in either direction (wholly outside) is
        refused with :class:`InputError`: the object cannot be where the box says.
        """
        if self.object.box is None:
            return self, None
        u0, v0, u1, v1 = self.object.box
        c = (min(max(u0, 0.0), width - 1.0), min(max(v0, 0.0), height - 1.0),
             min(max(u1, 0.0), width - 1.0), min(max(v1, 0.0), height - 1.0))
        box = [f"{x:g}" for x in self.object.box]
        if c[2] - c[0] < 1.0 or c[3] - c[1] < 1.0:
            raise InputError(
                f"{self.source} (episode {self.episode}): object.box [{', '.join(box)}] lies outside the "
                f"{width}x{height} {self.space} left image (u in [0, {width - 1}], v in [0, {height - 1}]); "
                f"give the box around the object in pixels of the left image at frame {self.frame}, or drop it"
            )
        if c == (u0, v0, u1, v1):
            return self, None
        message = (
            f"{self.source} (episode {self.episode}): object.box [{', '.join(box)}] crosses the border of the "
            f"{width}x{height} {self.space} left image; clipped to [{', '.join(f'{x:g}' for x in c)}]"
        )
        return replace(self, object=replace(self.object, box=c)), message

    def check_object_mask(self, mask: np.ndarray, *, max_fraction: float = MAX_OBJECT_FRACTION) -> None:
        """Raise :class:`InputError` when the frame-0 object mask grown from these prompts is background.

        ``mask``: (H, W) bool, the object at the prompt frame. Clicks on the background (tissue, table)
        grow a mask over most of the image, or one that reaches all four image borders; such an episode
        would extract and validate but track the scene instead of the object. Refused when the mask
        covers more than ``max_fraction`` of the image or touches every border.
        """
        mask = np.asarray(mask, dtype=bool)
        h, w = mask.shape
        fraction = float(mask.mean()) if mask.size else 0.0
        borders = sum(bool(edge.any()) for edge in (mask[0], mask[-1], mask[:, 0], mask[:, -1]))
        if fraction > max_fraction or borders == 4:
            pts = self.object.points_array().round(1).tolist()
            why = (f"covers {100 * fraction:.0f} % of the {w}x{h} image" if fraction > max_fraction
                   else "reaches all four image borders")
            raise InputError(
                f"{self.source} (episode {self.episode}): object.points {pts} look like clicks on the "
                f"background: the object mask they give at frame {self.frame} {why}; click on the object "
                "itself (and add a box around it, or negative_points on the background)"
            )

    def to_rectified(self, calibration: Any, rect: Any) -> Prompts:
        """The same prompts in RECTIFIED left-image pixels (a no-op when already rectified).

        Uses ``cv2.undistortPoints(pts, K1, D1, R=R1, P=P1)``; a box is first clipped to the raw image,
        then maps to the bounding box of its four mapped corners, clipped to the rectified image.
        """
        if self.space == "rectified":
            return self
        import cv2

        K1 = np.asarray(calibration.K1, dtype=np.float64)
        D1 = np.asarray(calibration.D1, dtype=np.float64)
        R1 = np.asarray(rect.R1, dtype=np.float64)
        P1 = np.asarray(rect.P1, dtype=np.float64)

        def m(uv: np.ndarray) -> np.ndarray:
            uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
            if uv.shape[0] == 0:
                return uv.reshape(0, 2)
            return cv2.undistortPoints(uv, K1, D1, R=R1, P=P1).reshape(-1, 2)

        def tup(a: np.ndarray) -> tuple[UV, ...]:
            return tuple((float(u), float(v)) for u, v in a)

        box = None
        if self.object.box is not None:
            u0, v0, u1, v1 = self.clipped_to(*calibration.image_size)[0].object.box  # warned by check_inside
            c = m(np.array([[u0, v0], [u1, v0], [u0, v1], [u1, v1]]))
            box = (float(c[:, 0].min()), float(c[:, 1].min()), float(c[:, 0].max()), float(c[:, 1].max()))
        obj = ObjectPrompt(
            points=tup(m(self.object.points_array())),
            box=box,
            negative_points=tup(m(self.object.negative_array())),
        )
        tools = []
        for t in self.tools:
            kp = m(t.keypoints())
            tools.append(ToolPrompt(name=t.name, jaw_tips=(tuple(kp[0]), tuple(kp[1])), jaw_base=tuple(kp[2])))
        out = replace(self, object=obj, tools=tuple(tools), space="rectified")
        # rectification may move part of the box out of the image: clip it there too (and say so)
        out, message = out.clipped_to(*calibration.image_size)
        if message:
            warnings.warn(message, PromptWarning, stacklevel=2)
        return out

    # ------------------------------------------------------------------ serialisation

    def to_dict(self) -> dict[str, Any]:
        """flowkit's ``prompts.json`` form (raw-space prompts only round-trip as raw)."""
        obj: dict[str, Any] = {"points": [list(p) for p in self.object.points]}
        if self.object.box is not None:
            obj["box"] = list(self.object.box)
        if self.object.negative_points:
            obj["negative_points"] = [list(p) for p in self.object.negative_points]
        return {
            "format": PROMPTS_FORMAT,
            "version": PROMPTS_VERSION,
            "frame": self.frame,
            "object": obj,
            "tools": [
                {"name": t.name, "jaw_tips": [list(p) for p in t.jaw_tips], "jaw_base": list(t.jaw_base)}
                for t in self.tools
            ],
        }

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "<memory>", episode: str = "<unknown>") -> Prompts:
        """Parse the ``prompts.json`` form; :class:`InputError` names the file, episode, field and fix.

        The structure (required fields, types, ranges, list lengths, unknown keys) is checked against
        ``schemas/prompts.schema.json``, whose field descriptions are the fixes; checked here are only what a
        schema cannot say: finite numbers, an ordered box, unique tool names.
        """

        def fail(field_name: str, problem: str, fix: str = f"write it as {_EXAMPLE}") -> InputError:
            return InputError(f"{source} (episode {episode}): {field_name}: {problem}; {fix}")

        bad = schema_problem(d, "prompts")
        if bad is not None:
            if bad.keyword in ("additionalProperties", "unevaluatedProperties"):
                fix = 'rename or remove it (keys starting with "_" are comments)'
            elif bad.problem == "missing":
                fix = f'add "{bad.field.rsplit(".", 1)[-1]}": {bad.expected}'
            else:
                fix = f"give {bad.expected}" if bad.expected else f"write it as {_EXAMPLE}"
            more = f" ({bad.others} more problem{'s' if bad.others > 1 else ''} in the file)" if bad.others else ""
            raise fail(bad.field, bad.problem + more, fix + " (schemas/prompts.schema.json)")

        def uv(value: Any, field_name: str) -> UV:
            arr = np.asarray(value, dtype=np.float64)  # the schema made it two numbers within +-32768
            if not np.all(np.isfinite(arr)):
                raise fail(field_name, f"{value!r} is not a [u, v] pair of finite numbers")
            return (float(arr[0]), float(arr[1]))

        def uv_list(value: list, field_name: str) -> tuple[UV, ...]:
            return tuple(uv(p, f"{field_name}[{i}]") for i, p in enumerate(value))

        obj = d["object"]
        points = uv_list(obj["points"], "object.points")
        box = None
        if obj.get("box") is not None:
            barr = np.asarray(obj["box"], dtype=np.float64)
            if not np.all(np.isfinite(barr)) or barr[0] >= barr[2] or barr[1] >= barr[3]:
                raise fail("object.box", f"{obj['box']!r} is not [u0, v0, u1, v1] with u0 < u1 and v0 < v1")
            box = tuple(float(x) for x in barr)
        negatives = uv_list(obj.get("negative_points", []), "object.negative_points")

        tools = []
        names: set[str] = set()
        for i, t in enumerate(d.get("tools", [])):
            where = f"tools[{i}]"
            if t["name"] in names:
                raise fail(f"{where}.name", f"tool name {t['name']!r} is used twice", "give each tool its own name")
            names.add(t["name"])
            tips = uv_list(t["jaw_tips"], f"{where}.jaw_tips")
            tools.append(ToolPrompt(name=t["name"], jaw_tips=(tips[0], tips[1]),
                                    jaw_base=uv(t["jaw_base"], f"{where}.jaw_base")))
        return cls(
            object=ObjectPrompt(points=points, box=box, negative_points=negatives),
            tools=tuple(tools),
            frame=0,
            space="raw",
            source=source,
            episode=episode,
        )


def load_prompts(path: Path, *, episode: str) -> Prompts:
    """Read and validate ``prompts.json`` at ``path`` for ``episode``.

    Raises :class:`InputError` naming the file, the episode and the fix for a missing file, invalid JSON,
    a missing object prompt or malformed fields. Check the coordinates against the image with
    :meth:`Prompts.check_inside`.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"{path} (episode {episode}): prompts file not found; write prompts.json next to the recording "
            f"(format: {_EXAMPLE})"
        )
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{path} (episode {episode}): cannot read ({exc.strerror}); check its permissions") from None
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise InputError(f"{path} (episode {episode}): not valid JSON ({exc}); fix the file (format: {_EXAMPLE})") from None
    return Prompts.from_dict(data, source=str(path), episode=episode)
