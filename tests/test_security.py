"""The secure profile on loopback: strangers get nothing in or out; an actor only its own part."""

import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from tests.helpers import SMALL_NETS
from zenpref.common.protocol import wire
from zenpref.common.service.security import CREDENTIALS, Secure, SecurityError, add_actor, make_certs, revoke
from zenpref.common.service.zenoh_config import BusSettings, free_port, zenoh_config

RUN = "secure-test"
ZENPREF = str(Path(sys.executable).parent / "zenpref")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs")
    make_certs(out, actors=("a", "b"))
    return out


class Router:
    """A secure router on a fixed endpoint, restartable: it reads its credentials at start."""

    def __init__(self, certs: Path) -> None:
        self.certs, self.endpoint = certs, f"tls/127.0.0.1:{free_port()}"
        self.session = self._open()

    def _open(self) -> zenoh.Session:
        secure = Secure(str(self.certs), "router")
        return zenoh.open(zenoh_config(BusSettings(mode="router", listen=(self.endpoint,), secure=secure)))

    def restart(self) -> None:
        self.session.close()
        self.session = self._open()

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def router(certs):
    running = Router(certs)
    yield running.endpoint
    running.close()


@pytest.fixture
def own_certs(certs, tmp_path):
    """A copy of the module's certificates that a test may add to and revoke from."""
    out = tmp_path / "certs"
    shutil.copytree(certs, out)
    return out


def client(endpoint: str, secure: Secure | None, raw: dict | None = None) -> zenoh.Session:
    conf = zenoh_config(BusSettings(mode="client", connect=(endpoint,), secure=secure))
    for path, value in (raw or {}).items():
        conf.insert_json5(path, value)
    return zenoh.open(conf)


def collect(session: zenoh.Session, key: str) -> list[str]:
    got: list[str] = []
    session.declare_subscriber(key, lambda s: got.append(str(s.key_expr)))
    return got


def until(done: Callable[[], bool], timeout_s: float = 10.0, then: Callable[[], None] | None = None) -> bool:
    """Poll `done` (calling `then` between polls) until it holds or the time is up."""
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return False
        if then is not None:
            then()
        time.sleep(0.25)
    return True


def zenpref(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([ZENPREF, *args], capture_output=True, text=True, timeout=120)


def test_keys_and_passwords_are_private_and_the_router_needs_its_dictionary(certs, tmp_path):
    for path in certs.iterdir():
        private = path.name.endswith(("-key.pem", ".password")) or path.name == "credentials.txt"
        assert (path.stat().st_mode & 0o077 == 0) == private or not private, path
    with pytest.raises(SecurityError, match="missing"):
        Secure(str(tmp_path), "a").check()
    with pytest.raises(SecurityError, match="identity"):
        Secure(str(certs), "intruder").check()
    with pytest.raises(SecurityError, match="identity"):
        Secure(str(certs), "no/such").check()


def test_an_actor_may_publish_trajectories_and_read_policy_weights_and_nothing_else(certs, router):
    keys = wire.Keys(RUN)
    learner = client(router, Secure(str(certs), "learner"))
    actor = client(router, Secure(str(certs), "a"))
    at_learner = collect(learner, f"{keys.root}/**")
    at_actor = collect(actor, keys.policy_weights)
    time.sleep(1.0)
    actor.put(keys.traj("a"), b"chunk")
    actor.put(keys.metrics("actor"), b"metrics")
    actor.put(keys.metrics("learner"), b"forged metrics")
    for forbidden in (keys.reward_weights, keys.policy_weights, keys.flow, keys.control, keys.feedback):
        actor.put(forbidden, b"forged")
    learner.put(keys.policy_weights, b"policy")
    time.sleep(1.0)
    assert at_learner.count(keys.traj("a")) == 1
    # Nothing the actor forged reached the learner (its own policy put is the one it sees).
    expected = [keys.traj("a"), keys.metrics("actor"), keys.policy_weights]
    assert sorted(at_learner) == sorted(expected)
    assert at_actor.count(keys.policy_weights) >= 1
    # Weights reach a subscribed actor; the reward model does not.
    spy = collect(actor, keys.reward_weights)
    time.sleep(0.5)
    learner.put(keys.reward_weights, b"reward")
    time.sleep(0.5)
    assert spy == []
    actor.close()
    learner.close()


def test_an_actor_may_publish_and_be_alive_only_as_itself(certs, router):
    keys = wire.Keys(RUN)
    learner = client(router, Secure(str(certs), "learner"))
    a = client(router, Secure(str(certs), "a"))
    trajectories = collect(learner, f"{keys.root}/traj/**")
    alive: list[str] = []
    learner.liveliness().declare_subscriber(
        f"{keys.root}/alive/**", lambda s: alive.append(str(s.key_expr)), history=True
    )
    time.sleep(1.0)
    # Forged first: the router passes a session's messages in order, so once a's own arrive,
    # the forged ones would have arrived before them.
    a.put(keys.traj("b"), b"as b")
    tokens = [a.liveliness().declare_token(keys.alive("actor", "b"))]
    tokens.append(a.liveliness().declare_token(keys.alive("learner", "learner")))
    tokens.append(a.liveliness().declare_token(keys.alive("actor", "a")))
    a.put(keys.traj("a"), b"as a")
    assert until(lambda: keys.traj("a") in trajectories and keys.alive("actor", "a") in alive)
    time.sleep(0.5)
    assert trajectories == [keys.traj("a")]
    assert alive == [keys.alive("actor", "a")]
    a.close()
    learner.close()


def test_a_revoked_actor_cannot_reconnect_after_the_router_restarts_while_the_others_go_on(own_certs):
    keys = wire.Keys(RUN)
    router = Router(own_certs)
    learner = client(router.endpoint, Secure(str(own_certs), "learner"))
    a = client(router.endpoint, Secure(str(own_certs), "a"))
    b = client(router.endpoint, Secure(str(own_certs), "b"))
    seen = collect(learner, f"{keys.root}/traj/*")
    time.sleep(1.0)

    def publish() -> None:
        a.put(keys.traj("a"), b"a")
        b.put(keys.traj("b"), b"b")

    assert until(lambda: {keys.traj("a"), keys.traj("b")} <= set(seen), then=publish)
    assert revoke(own_certs, "a")
    assert not any(line.startswith("a:") for line in (own_certs / CREDENTIALS).read_text().splitlines())
    router.restart()
    seen.clear()
    # a's certificate is still valid under the CA; its password is no longer in the router's
    # dictionary, and that alone keeps it out.
    with pytest.raises(zenoh.ZError):
        client(router.endpoint, Secure(str(own_certs), "a"))
    # b's session, and the learner's, reconnect by themselves and b's data flows again.
    assert until(lambda: keys.traj("b") in seen, timeout_s=30.0, then=publish)
    fresh = client(router.endpoint, Secure(str(own_certs), "b"))
    fresh.put(keys.traj("b"), b"fresh b")
    time.sleep(1.0)
    assert keys.traj("a") not in seen  # a's old session was not let back in either
    for session in (fresh, a, b, learner):
        session.close()
    router.close()


def test_the_router_reads_its_credentials_at_start_only_so_adding_or_revoking_needs_its_restart(own_certs):
    keys = wire.Keys(RUN)
    router = Router(own_certs)
    learner = client(router.endpoint, Secure(str(own_certs), "learner"))
    seen = collect(learner, f"{keys.root}/traj/*")
    add_actor(own_certs, "c")
    with pytest.raises(zenoh.ZError):
        client(router.endpoint, Secure(str(own_certs), "c"))  # not in the running router's dictionary
    revoke(own_certs, "b")
    client(router.endpoint, Secure(str(own_certs), "b")).close()  # still let in until the restart
    router.restart()
    c = client(router.endpoint, Secure(str(own_certs), "c"))
    assert until(lambda: keys.traj("c") in seen, then=lambda: c.put(keys.traj("c"), b"c"))
    with pytest.raises(zenoh.ZError):
        client(router.endpoint, Secure(str(own_certs), "b"))
    c.close()
    learner.close()
    router.close()


def test_a_peer_without_a_certificate_or_with_a_wrong_password_cannot_connect(certs, router, tmp_path):
    with pytest.raises(zenoh.ZError):
        client(router, None, {"transport/link/tls/root_ca_certificate": f'"{certs / "ca.pem"}"'})
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    for path in certs.iterdir():
        (wrong / path.name).write_bytes(path.read_bytes())
    (wrong / "a.password").write_text("guessed\n")
    with pytest.raises(zenoh.ZError):
        client(router, Secure(str(wrong), "a"))
    (wrong / "a.password").write_bytes((certs / "b.password").read_bytes())
    with pytest.raises(zenoh.ZError):
        client(router, Secure(str(wrong), "a"))  # another actor's password
    other_ca = tmp_path / "other"
    make_certs(other_ca)
    with pytest.raises(zenoh.ZError):
        client(router, Secure(str(other_ca), "learner"))  # a certificate from another CA


def test_certs_makes_one_identity_per_actor_and_adds_and_revokes_them(tmp_path):
    out = tmp_path / "certs"
    assert zenpref("certs", str(out), "--actors", "2").returncode == 0
    users = [line.split(":")[0] for line in (out / CREDENTIALS).read_text().splitlines()]
    assert users == ["router", "learner", "reward", "oracle", "actor-0", "actor-1"]
    for name in users:
        Secure(str(out), name).check()
    added = zenpref("certs", "add-actor", "evaluator", str(out))
    assert added.returncode == 0, added.stderr
    Secure(str(out), "evaluator").check()
    assert (out / CREDENTIALS).read_text().splitlines()[-1].startswith("evaluator:")
    for refused in (["add-actor", "evaluator"], ["add-actor", "learner"], ["add-actor", "a b"]):
        bad = zenpref("certs", *refused, str(out))
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert zenpref("certs", "revoke", "actor-1", str(out)).returncode == 0
    assert "actor-1:" not in (out / CREDENTIALS).read_text()
    again = zenpref("certs", "revoke", "actor-1", str(out))
    assert again.returncode == 2 and "actor-1" in again.stderr
    assert zenpref("certs", str(out)).returncode == 2  # never overwritten


def test_a_secure_actor_without_its_own_identity_is_refused_with_the_command_that_makes_it(tmp_path):
    out = tmp_path / "certs"
    make_certs(out, actors=("actor-0", "actor-1"))
    run_dir = tmp_path / "run"
    run = ["run", "--preset", "smoke", "--secure", str(out), "--run-dir", str(run_dir)]
    refused = zenpref(*run, "--actors", "3")
    assert refused.returncode == 2, refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    assert "actor-2" in refused.stderr and f"zenpref certs add-actor actor-2 {out}" in refused.stderr
    assert not run_dir.exists()  # refused before anything was written
    revoke(out, "actor-1")
    revoked = zenpref(*run, "--actors", "2")
    assert revoked.returncode == 2 and "actor-1" in revoked.stderr and CREDENTIALS in revoked.stderr
    actor = ["actor", "--run", "x", "--connect", "tls/127.0.0.1:9", "--secure", str(out)]
    nobody = zenpref(*actor, "--id", "nobody")
    assert nobody.returncode == 2 and f"zenpref certs add-actor nobody {out}" in nobody.stderr, nobody.stderr
    anonymous = zenpref(*actor)
    assert anonymous.returncode == 2 and "--id" in anonymous.stderr, anonymous.stderr


@pytest.mark.slow
@pytest.mark.processes
@pytest.mark.short_run
def test_a_whole_run_with_two_actors_works_under_the_secure_profile_each_actor_as_itself(tmp_path):
    from zenpref.common.persistence.checkpoint import Checkpointer
    from zenpref.common.settings.presets import resolve
    from zenpref.learner.state import LearnerState
    from zenpref.runtime.run.launcher import launch

    out = tmp_path / "certs"
    assert zenpref("certs", str(out), "--actors", "2").returncode == 0
    cfg = resolve("smoke", "pebble", ["schedule.total_env_steps=3000", *SMALL_NETS], name="secure-run")
    result = launch(cfg, tmp_path / "run", actors=2, timeout_s=400, secure_dir=out)
    assert result.endpoint.startswith("tls/")
    assert result.finished and result.labels > 0, (result.exit_codes, result.restarts)
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes
    assert result.evals and result.env_steps >= 3000
    assert {"actor-0", "actor-1"} <= set(result.joined)
    # Each actor's trajectories passed the router's per-identity rule for its own key.
    learner = Checkpointer(tmp_path / "run", "learner", cfg.to_json()).load(LearnerState)
    assert set(learner.per_actor) == {"actor-0", "actor-1"}
    assert all(steps > 0 for steps in learner.per_actor.values()), learner.per_actor
