"""The stacked detectors: one grouped network with folded batch norms gives each detector's own
output, and the runtime's one-pass detection finds what the detectors find one by one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.perception.detectors import StackedDetectors, stackable
from services.perception.pedestrians import PedestrianNet, PedestrianNetConfig, decode_detections
from services.perception.vehicles import VehicleNet


def _randomised(net: torch.nn.Module, seed: int) -> torch.nn.Module:
    """``net`` with random weights and batch-norm statistics (a trained net's are not 0 and 1)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=gen) * 0.2)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=gen) + 0.5)
    return net.eval()


def _pair() -> tuple[PedestrianNet, VehicleNet]:
    return _randomised(PedestrianNet(), 1), _randomised(VehicleNet(), 2)


def test_the_stacked_network_gives_each_detectors_own_output() -> None:
    peds, cars = _pair()
    images = torch.randint(0, 256, (2, 3, 144, 256), dtype=torch.uint8)
    with torch.inference_mode():
        want = [peds(images), cars(images)]
        got = StackedDetectors([peds, cars])(images)
    assert len(got) == 2
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape == (2, 3, 36, 64)
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4 * float(w.abs().max()))


def test_only_detectors_of_one_architecture_stack() -> None:
    peds, cars = _pair()
    other = VehicleNet(PedestrianNetConfig(channels=(8, 8, 16, 16, 16, 16)))
    assert stackable([peds, cars]) and not stackable([peds]) and not stackable([peds, other])
    with pytest.raises(ValueError, match="same channels"):
        StackedDetectors([peds, other])


def test_the_runtimes_one_pass_detection_equals_the_detectors_one_by_one() -> None:
    from services.perception.inference import PerceptionRuntime

    peds, cars = _pair()
    with torch.no_grad():  # some confident peaks for both
        peds.head.bias[0] = 2.0
        cars.head.bias[0] = 2.0
    runtime = PerceptionRuntime.__new__(PerceptionRuntime)  # only the detector attributes are used
    runtime.pedestrian_net, runtime.vehicle_net = peds, cars
    runtime._restack()
    images = torch.randint(0, 256, (2, 3, 144, 256), dtype=torch.uint8)
    found_peds, found_cars = runtime.detect(images)
    assert runtime._stacked is not None  # the one-pass path ran
    with torch.inference_mode():
        want_peds = decode_detections(peds(images), peds.config.score_threshold)
        want_cars = decode_detections(cars(images), cars.config.score_threshold)
    for got, want in ((found_peds, want_peds), (found_cars, want_cars)):
        assert [len(g) for g in got] == [len(w) for w in want] and sum(len(w) for w in want) > 0
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, atol=1e-3)
    runtime.vehicle_net = None  # one detector: its own pass, no stacking
    runtime._restack()
    only_peds, no_cars = runtime.detect(images)
    assert no_cars is None and [len(g) for g in only_peds] == [len(w) for w in want_peds]
