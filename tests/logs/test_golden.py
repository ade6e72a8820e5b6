"""The golden episode log (mcap conformance style: ``X.mcap`` beside ``X.json`` of its decoded content).

Regenerating it must reproduce the committed file byte for byte, which proves the writer is deterministic
(no wall-clock times, no random ids). After a deliberate contract change, rewrite both files with
``LOOPGAP_REGEN_GOLDEN=1 make test PYTEST_ARGS=tests/logs/test_golden.py`` and review the JSON diff.
"""

from __future__ import annotations

import base64
import io
import json
import os
from pathlib import Path

import orjson
from mcap.reader import make_reader

DATA = Path(__file__).resolve().parents[1] / "data"
GOLDEN_MCAP = DATA / "golden_episode.mcap"
GOLDEN_JSON = DATA / "golden_episode.json"


def _decode(data: bytes) -> dict:
    reader = make_reader(io.BytesIO(data))
    header = reader.get_header()
    messages = []
    for schema, channel, message in reader.iter_messages():
        messages.append({"topic": channel.topic, "schema": schema.name, "log_time": message.log_time,
                         "data": orjson.loads(message.data)})
    return {
        "header": {"profile": header.profile, "library": header.library},
        "metadata": [{"name": m.name, "metadata": dict(m.metadata)} for m in reader.iter_metadata()],
        "schemas": sorted({(m["topic"], m["schema"]) for m in messages}),
        "messages": messages,
    }


def _generate(episode_factory) -> bytes:  # noqa: ANN001
    buf = io.BytesIO()
    episode_factory(buf, frames=3, lidar=True)
    return buf.getvalue()


def test_golden_file_is_reproduced_byte_for_byte(episode_factory) -> None:  # noqa: ANN001
    data = _generate(episode_factory)
    if os.environ.get("LOOPGAP_REGEN_GOLDEN") == "1":
        GOLDEN_MCAP.write_bytes(data)
        doc = _decode(data)
        doc["schemas"] = [list(s) for s in doc["schemas"]]
        GOLDEN_JSON.write_text(json.dumps(doc, indent=1) + "\n")
    assert data == GOLDEN_MCAP.read_bytes(), "the writer's output changed; see this module's docstring"


def test_golden_file_decodes_to_its_json() -> None:
    doc = _decode(GOLDEN_MCAP.read_bytes())
    doc["schemas"] = [list(s) for s in doc["schemas"]]
    assert doc == json.loads(GOLDEN_JSON.read_text())
    lidar = [m for m in doc["messages"] if m["topic"] == "/lidar/points"]
    assert len(base64.b64decode(lidar[0]["data"]["data"])) == 8 * 4 * 4


def test_two_writes_are_identical(episode_factory, tmp_path: Path) -> None:  # noqa: ANN001
    assert _generate(episode_factory) == _generate(episode_factory)


def test_log_format_doc_matches_the_contract() -> None:
    from loopgap.logs.docs import BEGIN, END, render_topic_tables

    doc = (Path(__file__).resolve().parents[2] / "docs" / "log-format.md").read_text()
    generated = doc[doc.index(BEGIN): doc.index(END) + len(END)]
    assert generated == render_topic_tables(), "regenerate with: python -m loopgap.logs.docs"
