"""The emulator's configuration: YAML and mappings, overrides, errors, command-line flags."""

from __future__ import annotations

import logging
import shlex
import textwrap

import pytest

from fcbase.errors import ConfigError
from protocol import faults as fm
from protocol.linkemu import LinkEmulator, config_from_mapping, load_config, parse_config
from protocol.linkemu.cli import apply_flags, build_parser, load_from_args, main

EXAMPLE = textwrap.dedent(
    """\
    links: 6
    vehicle_port: 14540        # vehicles send here (+k-1)
    gcs_host: 127.0.0.1
    gcs_port: 14640            # the service listens here (+k-1)
    speed: 1.0
    seed: 0
    default:
      downlink: {delay: {model: sinusoid, bound: 0.08, frequency: 0.5, phase: 2.0},
                 jitter: 0.002, loss: 0.0}
      uplink:   {delay: {model: constant, value: 0.01}, loss: 0.0}
    overrides:
      3: {downlink: {outages: [[20, 30]]}, uplink: {outages: [[20, 30]]}}
    """
)


def test_the_example_of_the_issue():
    cfg = parse_config(EXAMPLE, "example.yaml")
    assert cfg.links == 6 and cfg.vehicle_port == 14540 and cfg.gcs_port == 14640
    one, three = cfg.link_faults(1), cfg.link_faults(3)
    assert one.downlink.delay == fm.sinusoid(0.08, 0.5, 2.0)
    assert one.downlink.jitter == fm.Jitter("uniform", bound=0.002)
    assert one.uplink.delay == fm.constant(0.01)
    assert one.downlink.outages == () and one.uplink.outages == ()
    # an override replaces only the keys it names
    assert three.downlink.outages == ((20.0, 30.0),) == three.uplink.outages
    assert three.downlink.delay == one.downlink.delay
    assert three.downlink.jitter == one.downlink.jitter
    assert three.uplink.delay == fm.constant(0.01)


def test_the_start_up_log_has_one_line_per_faulty_direction():
    lines = LinkEmulator(parse_config(EXAMPLE)).describe()
    assert "6 link(s)" in lines[0] and "seed 0" in lines[0]
    assert "127.0.0.1:14540..14545" in lines[1] and "127.0.0.1:14640..14645" in lines[1]
    faults = lines[2:]
    assert len(faults) == 12
    assert "link 3 downlink: delay sinusoid" in faults[4] and "outages [20, 30) s" in faults[4]
    assert "outages" not in faults[0]
    clean = LinkEmulator({"links": 2}).describe()
    assert clean[-1].endswith("no faults configured (transparent proxy)")


def test_defaults_shorthands_and_units():
    cfg = config_from_mapping(
        {
            "default": {
                "downlink": {"delay": "80 ms", "jitter": {"model": "normal", "std": "1 ms"}},
                "uplink": {
                    "delay": 0.01,
                    "jitter": "2 ms",
                    "burst": {"p_good_to_bad": 0.01, "p_bad_to_good": 0.5},
                },
            },
            "delay_scale": 2.0,
        }
    )
    f = cfg.link_faults(1)
    assert cfg.links == 1 and cfg.speed == 1.0 and cfg.queue_limit == 4096
    assert f.downlink.delay == fm.constant(0.08)
    assert f.downlink.jitter == fm.Jitter("normal", std=0.001)
    assert f.uplink.jitter == fm.Jitter("uniform", bound=0.002)
    assert f.uplink.burst == fm.GilbertElliott(0.01, 0.5, 1.0)
    assert f.downlink.scale == f.uplink.scale == 2.0


def test_lists_from_python_are_accepted():
    cfg = config_from_mapping({"default": {"uplink": {"outages": [[1, 2], [3, 4]]}}})
    assert cfg.link_faults(1).uplink.outages == ((1.0, 2.0), (3.0, 4.0))


def test_trace_from_csv_relative_to_the_config(tmp_path):
    (tmp_path / "traces").mkdir()
    (tmp_path / "traces" / "d.csv").write_text(
        "# recorded\nt_s,delay_s\n0,0.01\n1,0.03\n\n2,0.02\n"
    )
    path = tmp_path / "emu.yaml"
    path.write_text(
        "default:\n  downlink:\n    delay: {model: trace, file: traces/d.csv, loop: true}\n"
    )
    f = load_config(path).link_faults(1).downlink
    assert f.delay == fm.trace([0, 1, 2], [0.01, 0.03, 0.02], loop=True)


def test_trace_errors_name_the_file_and_line(tmp_path):
    (tmp_path / "bad.csv").write_text("t_s,delay_s\n0,0.01\n1,oops\n")
    path = tmp_path / "emu.yaml"
    path.write_text("default:\n  downlink:\n    delay: {model: trace, file: bad.csv}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert "emu.yaml:3: default.downlink.delay" in str(info.value)
    assert "bad.csv:3: expected numbers" in str(info.value)
    path.write_text(
        "default:\n  downlink:\n    delay: {model: trace, points: [[0, 0.1], [0, 0.2]]}\n"
    )
    with pytest.raises(ConfigError, match="link 1 downlink: trace point 1: times must increase"):
        load_config(path)


def errors_of(text: str) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(textwrap.dedent(text), "emu.yaml")
    assert isinstance(info.value, ValueError)
    return str(info.value).splitlines()


def test_errors_name_file_line_and_key_path():
    issues = errors_of(
        """\
        links: 2
        default:
          downlink:
            dealy: 0.01
            loss: 1.5
          uplink:
            delay: {model: sinus, bound: 0.1}
        speed: -1
        """
    )
    assert issues[0].startswith("emu.yaml:4: default.downlink.dealy: unknown key 'dealy'")
    assert "did you mean 'delay'?" in issues[0]
    assert issues[1].startswith("emu.yaml:5: default.downlink.loss:")
    assert "1.5" in issues[1]
    assert issues[2].startswith("emu.yaml:7: default.uplink.delay")
    assert "sinus" in issues[2]
    assert issues[3].startswith("emu.yaml:8: speed:")


def test_overrides_must_name_existing_links_and_be_consistent():
    (issue,) = errors_of("links: 2\noverrides:\n  3: {uplink: {loss: 0.1}}\n")
    assert "overrides name links [3]" in issue
    (issue,) = errors_of("links: 2\noverrides:\n  2: {uplink: {reorder: 0.1}}\n")
    assert issue.startswith("emu.yaml:3: overrides.2.uplink: link 2 uplink: reorder > 0 needs")
    (issue,) = errors_of("default: {downlink: {outages: [[5, 1]]}}\n")
    assert "outage 0: expected [start, end)" in issue


def test_strict_types():
    assert any("links" in i for i in errors_of("links: true\n"))
    assert any("fifo" in i for i in errors_of("default: {uplink: {fifo: 1}}\n"))
    assert any("seed" in i for i in errors_of("seed: 1.5\n"))


def test_yaml_syntax_errors_are_config_errors():
    (issue,) = errors_of("links: [1\n")
    assert issue.startswith("emu.yaml:")


# -- command line ------------------------------------------------------------------------
def test_flags_build_a_configuration():
    args = build_parser().parse_args(
        shlex.split(
            "--links 3 --vehicle-port 0 --gcs-port 20000 --delay-ms 40 --uplink-delay-ms 15 "
            "--jitter-ms 2 --loss 0.05 --outage 2:1:3 --outage all:10:11 --speed 4 --seed 9"
        )
    )
    cfg = load_from_args(args)
    assert (cfg.links, cfg.vehicle_port, cfg.gcs_port, cfg.speed, cfg.seed) == (3, 0, 20000, 4, 9)
    one, two = cfg.link_faults(1), cfg.link_faults(2)
    assert one.downlink.delay == fm.constant(0.04) and one.uplink.delay == fm.constant(0.015)
    assert one.downlink.loss == one.uplink.loss == 0.05
    assert one.uplink.jitter == fm.Jitter(bound=0.002)
    assert one.downlink.outages == ((10.0, 11.0),)
    assert two.downlink.outages == ((1.0, 3.0), (10.0, 11.0)) == two.uplink.outages


def test_flags_override_the_file(tmp_path):
    path = tmp_path / "emu.yaml"
    path.write_text(EXAMPLE)
    args = build_parser().parse_args(["--config", str(path), "--links", "4", "--outage", "3:40:50"])
    cfg = load_from_args(args)
    assert cfg.links == 4
    # link 3 keeps the outage of the file and gains the new one
    assert cfg.link_faults(3).downlink.outages == ((20.0, 30.0), (40.0, 50.0))
    assert cfg.link_faults(1).downlink.delay == fm.sinusoid(0.08, 0.5, 2.0)


def test_apply_flags_leaves_its_input_alone():
    data = {"default": {"uplink": {"loss": 0.1}}}
    args = build_parser().parse_args(["--loss", "0.2"])
    assert apply_flags(data, args)["default"]["uplink"]["loss"] == 0.2
    assert data == {"default": {"uplink": {"loss": 0.1}}}


@pytest.mark.parametrize("flag", ["--loss=2", "--outage=0:1:2", "--outage=1:5:2", "--links=0"])
def test_bad_flags_are_rejected(flag, capsys):
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args([flag])
    assert info.value.code == 2


def test_check_prints_the_configuration(tmp_path, capsys):
    path = tmp_path / "emu.yaml"
    path.write_text(EXAMPLE)
    assert main(["--config", str(path), "--check"]) == 0
    out = capsys.readouterr().out
    assert "link 3 uplink: delay constant 10 ms, outages [20, 30) s" in out


def test_a_bad_file_is_reported_not_raised(tmp_path, capsys):
    path = tmp_path / "emu.yaml"
    path.write_text("links: 0\n")
    assert main(["--config", str(path), "--check"]) == 2
    assert "emu.yaml:1: links:" in capsys.readouterr().err
    assert main(["--config", str(tmp_path / "missing.yaml")]) == 2


def test_an_injected_clock_overrides_speed(caplog):
    from protocol.clock import SimClock

    caplog.set_level(logging.WARNING, logger="protocol.linkemu")
    emu = LinkEmulator({"links": 1}, clock=SimClock(0.01, speed=3.0))
    assert not caplog.records
    assert "speed 3" in emu.describe()[0]
    LinkEmulator({"links": 1, "speed": 2.0}, clock=SimClock(0.01, speed=3.0))
    assert "configured speed 2 ignored" in caplog.text
