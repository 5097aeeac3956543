from services.runtime.cli import service_parser, settings_from_args
from services.runtime.settings import ServiceSettings


def test_flags_override_the_environment(monkeypatch):
    monkeypatch.setenv("DGP_MPC_VEHICLE", "from-env")
    monkeypatch.setenv("DGP_MPC_METRICS_PORT", "9100")
    parser = service_parser("mpc", "test")
    settings = settings_from_args("mpc", ServiceSettings, parser.parse_args(["--vehicle", "from-flag"]))
    assert settings.vehicle == "from-flag"
    assert settings.metrics_port == 9100  # not given as a flag: the environment's value


def test_bad_settings_are_reported_not_raised(capsys):
    parser = service_parser("mpc", "test")
    assert settings_from_args("mpc", ServiceSettings, parser.parse_args(["--vehicle", "a/b"])) is None
    assert "dgp serve mpc: bad settings" in capsys.readouterr().err


def test_epilog_lists_service_and_common_variables():
    text = service_parser("goal-flow", "test", extra_env=(("NUM_GOALS", "K"),)).format_help()
    assert "DGP_GOAL_FLOW_NUM_GOALS" in text and "DGP_GOAL_FLOW_ZENOH_CONNECT" in text
