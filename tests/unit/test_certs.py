"""A run's certificates (security/certs.py) and the access control generated from the roles (security/acl.py)."""

from __future__ import annotations

import datetime as dt
import json
import shutil
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID
from typer.testing import CliRunner

from cic_swarm.cli import app
from cic_swarm.errors import ConfigError
from cic_swarm.security.acl import MESSAGES, access_control, zenoh_json5, zenoh_settings
from cic_swarm.security.certs import Identity, load_identity, make_run_certs, roles
from cic_swarm.transport.keys import PUBLISHERS, Keys
from cic_swarm.transport.zenoh_bus import MAX_MESSAGE_BYTES, BusConfig

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    make_run_certs(d, 3, run="demo")
    return d


def test_one_key_and_certificate_per_role_keys_0600_common_name_is_the_role(folder: Path) -> None:
    assert roles(3) == ["world", "herder-0", "herder-1", "herder-2", "operator", "monitor", "router"]
    ca = x509.load_pem_x509_certificate((folder / "ca.crt").read_bytes())
    for role in roles(3):
        cert = x509.load_pem_x509_certificate((folder / f"{role}.crt").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE((folder / f"{role}.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((folder / "ca.key").stat().st_mode) == 0o600
    assert json.loads((folder / "run.json").read_text())["herders"] == 3
    identity = load_identity(folder, "herder-1")
    assert identity.run == "demo" and identity.cert.endswith("herder-1.crt")


def test_an_existing_folder_is_never_overwritten_without_force(tmp_path: Path) -> None:
    make_run_certs(tmp_path, 1)
    before = (tmp_path / "ca.crt").read_bytes()
    with pytest.raises(ConfigError, match=r"already holds ca.crt.*--force"):
        make_run_certs(tmp_path, 1)
    make_run_certs(tmp_path, 1, force=True)
    assert (tmp_path / "ca.crt").read_bytes() != before


def test_an_expired_certificate_is_refused_in_one_line(tmp_path: Path) -> None:
    make_run_certs(tmp_path, 2, days=-1)
    with pytest.raises(ConfigError, match=r"certificate .*world.crt expired on .* UTC: make new ones") as e:
        load_identity(tmp_path, "world")
    assert "\n" not in str(e.value)
    make_run_certs(tmp_path, 2, days=1, force=True)
    later = dt.datetime.now(dt.UTC) + dt.timedelta(days=2)
    with pytest.raises(ConfigError, match="expired"):
        load_identity(tmp_path, "world", now=later)


def test_a_certificate_of_another_authority_is_refused(tmp_path: Path, folder: Path) -> None:
    mine = tmp_path / "mine"
    make_run_certs(mine, 3)
    for ext in ("crt", "key"):  # herder-1's files from another run's folder
        shutil.copy(folder / f"herder-1.{ext}", mine / f"herder-1.{ext}")
    with pytest.raises(ConfigError, match=r"herder-1.crt was not issued by the authority .*ca.crt"):
        load_identity(mine, "herder-1")


def test_a_certificate_of_another_role_is_refused(tmp_path: Path) -> None:
    make_run_certs(tmp_path, 3)
    for ext in ("crt", "key"):
        shutil.copy(tmp_path / f"herder-1.{ext}", tmp_path / f"herder-2.{ext}")
    with pytest.raises(ConfigError, match=r"herder-2.crt is for the role 'herder-1', not 'herder-2'"):
        load_identity(tmp_path, "herder-2")
    with pytest.raises(ConfigError, match=r"herders 0 … 2, not herder-3"):
        load_identity(tmp_path, "herder-3")
    with pytest.raises(ConfigError, match="unknown role 'admin'"):
        load_identity(tmp_path, "admin")


def test_a_key_others_can_read_or_of_another_certificate_is_refused(tmp_path: Path) -> None:
    make_run_certs(tmp_path, 1)
    (tmp_path / "world.key").chmod(0o644)
    with pytest.raises(ConfigError, match=r"world.key is readable by others \(mode 0644\): chmod 600"):
        load_identity(tmp_path, "world")
    (tmp_path / "world.key").chmod(0o600)
    shutil.copy(tmp_path / "router.key", tmp_path / "world.key")
    with pytest.raises(ConfigError, match=r"world.key does not belong to its certificate"):
        load_identity(tmp_path, "world")
    with pytest.raises(ConfigError, match="no such folder"):
        load_identity(tmp_path / "nope", "world")


# -- the access control ------------------------------------------------------------------------------------
def _allowed(acl: dict[str, object], role: str, message: str, flow: str = "ingress") -> set[str]:
    rules = {r["id"]: r for r in acl["rules"]}  # type: ignore[attr-defined]
    (policy,) = [p for p in acl["policies"] if p["subjects"] == [role]]  # type: ignore[attr-defined]
    out: set[str] = set()
    for rule_id in policy["rules"]:
        rule = rules[rule_id]
        if message in rule["messages"] and flow in rule["flows"]:
            out |= set(rule["key_exprs"])
    return out


def test_each_role_may_publish_only_its_key_families() -> None:
    acl = access_control(3, "demo")
    k = Keys("demo")
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {r: [r] for r in roles(3)}
    assert _allowed(acl, "herder-1", "put") == {k.herder_info(1), k.herder_cmd(1), k.herder_status(1)}
    assert _allowed(acl, "herder-1", "liveliness_token") == {k.alive_herder(1)}
    assert _allowed(acl, "world", "put") == {k.world_all, k.herders("meas"), k.ctl_start, k.ctl_stop}
    assert (
        _allowed(acl, "world", "declare_queryable") == _allowed(acl, "world", "reply") == {k.world_scenario}
    )
    assert _allowed(acl, "operator", "put") == {k.ctl_start, k.ctl_stop}
    assert _allowed(acl, "monitor", "put") == set()
    assert _allowed(acl, "monitor", "declare_subscriber") == {k.all}
    for role in ("herder-0", "operator", "monitor"):
        assert _allowed(acl, role, "reply") == set() and _allowed(acl, role, "declare_queryable") == set()
    # the table the code checks says the same: who publishes each family
    assert {f for f, who in PUBLISHERS.items() if "operator" in who} == {"ctl/start", "ctl/stop"}
    assert {f for f, who in PUBLISHERS.items() if "herder" in who} == {
        "herder/info",
        "herder/cmd",
        "herder/status",
    }
    assert set(MESSAGES) == set(acl["rules"][0]["messages"])  # egress: everything, to members


def test_without_a_run_the_rules_hold_for_any_run_id() -> None:
    assert _allowed(access_control(2), "herder-0", "put") == {
        "cic/@v1/*/herder/0/info",
        "cic/@v1/*/herder/0/cmd",
        "cic/@v1/*/herder/0/status",
    }


def test_zenoh_takes_the_secure_profile(folder: Path) -> None:
    conf = BusConfig(listen=("tls/127.0.0.1:0",), settings=zenoh_settings(load_identity(folder, "world")))
    z = conf.to_zenoh()
    assert json.loads(z.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(z.get_json("access_control/enabled")) is True
    assert json.loads(z.get_json("transport/link/rx/max_message_size")) == MAX_MESSAGE_BYTES
    text = (folder / "w.json5").write_text(zenoh_json5(load_identity(folder, "world"), MAX_MESSAGE_BYTES))
    assert text and BusConfig.from_file(folder / "w.json5").mode == "peer"  # a file Zenoh accepts


def test_certs_command_writes_certificates_and_zenoh_configs(tmp_path: Path) -> None:
    r = CliRunner().invoke(
        app, ["certs", str(tmp_path / "c"), "--herders", "2", "--run", "r1", "--days", "2"]
    )
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "c" / "zenoh").iterdir()) == sorted(
        f"{x}.json5" for x in roles(2)
    )
    again = CliRunner().invoke(app, ["certs", str(tmp_path / "c"), "--herders", "2"])
    assert again.exit_code == 2 and "--force" in again.output


def test_a_bad_certificate_stops_a_command_before_it_connects(tmp_path: Path) -> None:
    make_run_certs(tmp_path, 2, days=-1)
    r = CliRunner().invoke(app, ["list", "--connect", "tls/127.0.0.1:9", "--tls", str(tmp_path)])
    assert r.exit_code == 2 and "monitor.crt expired on" in r.output
    make_run_certs(tmp_path, 2, force=True)
    r = CliRunner().invoke(
        app, ["agent", "--run", "x", "--id", "5", "--connect", "tls/127.0.0.1:9", "--tls", str(tmp_path)]
    )
    assert r.exit_code == 2 and "not herder-5" in r.output
    r = CliRunner().invoke(app, ["echo", "k", "--connect", "tcp/127.0.0.1:9", "--tls", str(tmp_path)])
    assert r.exit_code == 2 and "with --tls every endpoint is tls/HOST:PORT" in r.output


EXAMPLE = REPO / "deploy" / "zenoh" / "secure-router.example.json5"


def render_example() -> str:
    """The router's config of a 5-herder run ``demo`` with its certificates in /etc/cic-swarm/certs."""
    where = "/etc/cic-swarm/certs"
    identity = Identity("router", f"{where}/ca.crt", f"{where}/router.crt", f"{where}/router.key", "demo", 5)
    return zenoh_json5(identity, MAX_MESSAGE_BYTES)


def test_the_shipped_secure_example_is_what_the_code_generates() -> None:
    """deploy/zenoh/secure-router.example.json5 (rewrite it with `python tests/unit/test_certs.py`)."""
    assert EXAMPLE.read_text(encoding="utf-8") == render_example()


if __name__ == "__main__":
    EXAMPLE.write_text(render_example(), encoding="utf-8")


def test_tls_and_a_zenoh_config_file_combine(folder: Path, tmp_path: Path) -> None:
    """--zenoh-config is read first, the flags and --tls are written over it."""
    from cic_swarm.cli import _bus_config

    conf_file = tmp_path / "z.json5"
    conf_file.write_text('{ mode: "peer", transport: { link: { tx: { lease: 3000 } } } }')
    conf = _bus_config("peer", None, ["tls/127.0.0.1:7447"], conf_file, False, folder, "herder-2")
    assert conf.config_file == str(conf_file) and conf.lease_s == 3.0
    assert conf.listen == ("tls/127.0.0.1:0",) and conf.connect == ("tls/127.0.0.1:7447",)
    z = conf.to_zenoh()
    assert json.loads(z.get_json("transport/link/tls/listen_certificate")).endswith("herder-2.crt")
    assert json.loads(z.get_json("transport/link/protocols")) == ["tls"]
