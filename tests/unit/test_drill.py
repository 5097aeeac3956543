"""The drills' own parts: the fuzzer catches a decoder that raises the wrong thing, every real
decoder holds under it, the PNG bomb is what it claims, and reports say what held."""

from __future__ import annotations

import io
import json

import pytest
from PIL import Image

from clients.drill.bombs import PNG_BOMB_SIDE_PX, png_bomb
from clients.drill.fuzz import fuzz_one, run_fuzz
from clients.drill.report import DrillReport
from clients.drill.samples import PAYLOAD_DECODERS, valid_messages
from services.runtime import codec


def test_every_wire_decoder_answers_generated_inputs_with_a_value_or_a_decode_error() -> None:
    report = run_fuzz(200, seed=1)
    assert report.held, report.render()
    assert set(report.figures) == set(PAYLOAD_DECODERS())
    for name, figures in report.figures.items():
        assert figures["inputs"] >= 200, name
        assert figures["decode_errors"] > 0 and figures["accepted"] > 0, (name, figures)  # both kinds reached


@pytest.mark.slow
def test_five_thousand_inputs_per_decoder() -> None:
    report = run_fuzz(5000, seed=2)
    assert report.held, report.render()


def test_the_fuzzer_catches_a_decoder_that_raises_anything_but_decode_error() -> None:
    def fragile(payload: bytes) -> object:
        if len(payload) > 30 and payload[5] % 3 == 0:
            raise KeyError("oops")
        return codec.decode_control(payload)

    report = DrillReport("fuzz")
    figures = fuzz_one("Control", fragile, valid_messages()["Control"], 300, 0.5, 0, report)
    assert not report.held and figures["inputs"] == 300
    assert "KeyError" in report.claims[0].detail


def test_the_png_bomb_is_a_small_file_of_169_megapixels_that_the_codec_refuses_unread() -> None:
    data = png_bomb()
    assert len(data) < 30_000
    with Image.open(io.BytesIO(data)) as pil:
        assert pil.size == (PNG_BOMB_SIDE_PX, PNG_BOMB_SIDE_PX)
    with pytest.raises(codec.DecodeError, match="exceeds the limit"):
        codec.decode_image_file(data, "png")


def test_a_report_holds_only_when_every_claim_did(tmp_path) -> None:
    report = DrillReport("x")
    assert not report.held  # nothing checked is not a pass
    report.check("a", True, "1 ms")
    assert report.held
    report.check("b", False, "slow")
    assert not report.held and "[FAILED] b: slow" in report.render()
    report.write_json(tmp_path / "r.json")
    assert json.loads((tmp_path / "r.json").read_text())["held"] is False
