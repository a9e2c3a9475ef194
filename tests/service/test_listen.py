"""listen_problem: the system's reason a server cannot listen, for the line serve ends with."""

from __future__ import annotations

import socket

from service.listen import listen_problem


def test_a_free_port_has_no_problem_and_a_taken_one_is_in_use() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        taken.listen()
        assert listen_problem("127.0.0.1", port) == "Address already in use"
    assert listen_problem("127.0.0.1", port) is None  # closed: free again


def test_an_address_of_another_machine_or_no_machine_is_said_so() -> None:
    # 192.0.2.1 is TEST-NET-1 (RFC 5737): never an address of this machine
    assert listen_problem("192.0.2.1", 0) == "Cannot assign requested address"
    assert "does not resolve" in listen_problem("no-such-host.invalid", 0)


def test_a_bracketed_ipv6_host_is_the_address_inside() -> None:
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        assert listen_problem("[::1]", 0) is not None  # no IPv6 loopback here: said why
        return
    assert listen_problem("[::1]", 0) is None
