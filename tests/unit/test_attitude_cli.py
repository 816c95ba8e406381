"""`cofuse attitude` options and its sample loop, without Zenoh or a serial port."""

import argparse
import math
from pathlib import Path

import pytest
from cofuse.services.attitude import cli
from cofuse.shared.config import ConfigError
from cofuse.shared.imu_formats import Attitude, RawImuSample, format_raw_imu_line
from cofuse.shared.messages import AttitudeSample, decode
from cofuse.shared.service import Counters

SITE = Path(__file__).resolve().parents[2] / "configs" / "site.toml"


def args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(["--node", "mn1a", "--port", "loop://", "--site-config", str(SITE),
                              *argv])


@pytest.mark.parametrize("argv, option", [
    (("--raw-rate", "0"), "--raw-rate"),
    (("--raw-rate", "-50"), "--raw-rate"),
    (("--raw-rate", "nan"), "--raw-rate"),
    (("--raw-rate", "inf"), "--raw-rate"),
    (("--health-period", "0"), "--health-period"),
    (("--yaw-offset", "inf"), "--yaw-offset"),
    (("--baudrate", "0"), "--baudrate"),
])
def test_bad_options_are_config_errors(argv, option):
    with pytest.raises(ConfigError, match=option):
        cli.build_config(args(*argv))


def test_bad_raw_rate_exits_2(capsys):
    assert cli.run(args("--format", "raw-imu", "--raw-rate", "0")) == 2
    assert "--raw-rate" in capsys.readouterr().err


class _DivergedDecoder:
    """Yields a NaN attitude between good ones, as a diverged AHRS would."""

    def __init__(self) -> None:
        self.resets = 0

    def feed(self, data: bytes) -> list[Attitude]:
        return [Attitude(0.1, 0.2, 0.3), Attitude(math.nan, 0.0, 0.0), Attitude(0.1, 0.2, 0.3)]

    def reset(self) -> None:
        self.resets += 1


def test_an_invalid_attitude_is_dropped_and_the_decoder_reset():
    config = cli.build_config(args())
    counters = Counters()
    decoder = _DivergedDecoder()
    for _ in range(2):
        payloads = cli.encoded_samples(config, decoder, b"x", 7, counters)
        assert len(payloads) == 1
        assert decode(AttitudeSample, payloads[0]).roll == pytest.approx(0.1)
    assert counters["invalid_attitude"] == 2 and decoder.resets == 2


def test_an_out_of_range_raw_line_does_not_poison_the_ahrs():
    config = cli.build_config(args("--format", "raw-imu", "--raw-rate", "100"))
    counters = Counters()
    decoder = cli.RawImuDecoder(counters, config.raw_rate)
    level = [format_raw_imu_line(RawImuSample(10.0 * k, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), None))
             for k in range(400)]
    data = "".join(level[:200]) + "4000,1e300,1e300,1e300,1e300,0,0\n" + "".join(level[200:])
    payloads = cli.encoded_samples(config, decoder, data.encode(), 7, counters)
    assert counters["malformed_line"] == 1 and counters["invalid_attitude"] == 0
    assert payloads
    last = decode(AttitudeSample, payloads[-1])
    assert all(math.isfinite(v) for v in (last.roll, last.pitch, last.yaw))
    assert abs(last.roll) < 0.01 and abs(last.pitch) < 0.01
