"""Zenoh over TLS between robots, router and replicas, with certificates the test makes
(openssl): a robot that trusts the CA is served through a TLS router by a replica that
reaches the router over TLS too; a robot that trusts another CA, or speaks plain TCP
to the TLS port, gets nothing; settings that cannot work are refused at start."""

import shutil

import numpy as np
import pytest
import zenoh

from clients.errors import ServiceError
from clients.policy import Observation
from clients.remote import ZenohQueryPolicy
from clients.zenoh_client import ZenohTls
from service.config import load_settings
from service.testing import RunningServer, free_port, make_test_pki
from training.synthetic_bundle import random_images, random_state, write_test_bundle

pytestmark = [pytest.mark.slow, pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")]
TOKEN = "tls-token"
#: a peer that cannot open its link: Zenoh refuses to open the session, or no reply ever comes
REFUSED = (zenoh.ZError, ServiceError)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_test_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def tls_router(pki):
    import zenoh

    from service.zenoh_router import router_config

    endpoint = f"tls/127.0.0.1:{free_port()}"
    session = zenoh.open(router_config([endpoint], certificate=pki["cert"], private_key=pki["key"]))
    yield endpoint
    session.close()


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("tls") / "bundle")


def test_robot_router_and_replica_over_tls(tb, pki, tls_router):
    rng = np.random.default_rng(0)
    obs = [Observation(images=random_images(tb, rng), state=random_state(tb, rng), frame_id=i) for i in range(2)]
    request = Observation(**{**obs[1].__dict__, "history": (obs[0],)})
    with RunningServer(tb.path, server_id="tls-replica", zenoh_connect=[tls_router], zenoh_tls_root_ca=pki["ca"],
                       token=TOKEN, max_age_s=30):
        with ZenohQueryPolicy([tls_router], session_id="tls-arm", namespace="test", token=TOKEN,
                              tls=ZenohTls(root_ca=pki["ca"])) as robot:
            assert robot.client.replicas.wait(lambda live: "tls-replica" in live, 10)
            assert robot.act(request).actions.shape == (16, 10)
            assert robot.client.last_replica == "tls-replica"
        # a robot that trusts another CA never gets a session, let alone a chunk
        with pytest.raises(REFUSED):
            with ZenohQueryPolicy([tls_router], session_id="mitm", namespace="test", token=TOKEN, timeout=1.0,
                                  tls=ZenohTls(root_ca=pki["other_ca"])) as stranger:
                stranger.act(request)
        # nor does one that speaks plain TCP to the TLS port
        plain = tls_router.replace("tls/", "tcp/")
        with pytest.raises(REFUSED):
            with ZenohQueryPolicy([plain], session_id="plain", namespace="test", token=TOKEN, timeout=1.0) as p:
                p.act(request)


def test_tls_settings_that_cannot_work_are_refused_naming_the_field(pki, tmp_path):
    base = {"bundle": str(tmp_path)}
    with pytest.raises(ValueError, match="zenoh_tls_root_ca"):
        load_settings({**base, "zenoh_connect": ["tls/127.0.0.1:7447"]}, config_file=None)
    with pytest.raises(ValueError, match="zenoh_tls_certificate"):
        load_settings({**base, "zenoh_listen": ["tls/127.0.0.1:7447"]}, config_file=None)
    with pytest.raises(ValueError, match="zenoh_tls_private_key"):
        load_settings({**base, "zenoh_tls_certificate": pki["cert"]}, config_file=None)
    with pytest.raises(ValueError, match="zenoh_tls_root_ca"):
        load_settings({**base, "zenoh_tls_root_ca": str(tmp_path / "missing.pem")}, config_file=None)
    ok = load_settings({**base, "zenoh_listen": ["tls/127.0.0.1:7447"], "zenoh_tls_certificate": pki["cert"],
                        "zenoh_tls_private_key": pki["key"]}, config_file=None)
    assert str(ok.zenoh_tls_certificate) == pki["cert"]
    with pytest.raises(ValueError, match="FOCUSPOOL_TLS_ROOT_CA"):
        from clients.zenoh_client import zenoh_client_config

        zenoh_client_config(["tls/127.0.0.1:7447"])
