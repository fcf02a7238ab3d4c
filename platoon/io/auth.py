"""Who may publish what on a run's bus: per-node credentials and the router's access control.

Nothing here is security of our own: Zenoh authenticates every session against the router's
dictionary (``transport/auth/usrpwd``) and its ``access_control`` interceptor drops, at the
router, every message a rule does not allow (default deny).  This module only writes down, per
run, which node is which user and what each may do:

* every node may *read* the run (subscribe, query, liveliness queries and subscriptions on
  ``platoon/<run>/**``) and receive anything of it;
* each may *write* only the keys its node of the run's graph declares (:mod:`platoon.io.graph`:
  a controller ``cmd/<robot>``, ``mpc/<robot>/diagnostics`` and, if someone hears it, its
  ``radio/plan/<robot>``; the recorder nothing); each declares only its own liveliness token.

The launcher's own session is the router's (local, not subject to the rules), which is how
``control/stop`` goes out.  Credentials are files (``{"user", "password"}``, mode 0600) in a
folder of mode 0700 that the launcher removes when the run ends.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any

from platoon.errors import UsageError
from platoon.io.graph import RunGraph

__all__ = ["RunAuth", "access_control", "credential_file", "read_credential"]

#: Messages a node sends to read (all nodes, on the whole run).
_READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
#: Everything the router may deliver to a node of the run.
_DELIVER = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def access_control(graph: RunGraph) -> dict[str, Any]:
    """The router's ``access_control`` config for the run's nodes (user = node name).

    Each node may put what its :class:`~platoon.io.graph.NodeSpec` declares, serve what it
    serves and declare its own liveliness token.
    """
    keys = graph.keys
    rules: list[dict[str, Any]] = [
        {
            "id": "read the run",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": _READ,
            "key_exprs": [keys.all],
        },
        {
            "id": "receive the run",
            "permission": "allow",
            "flows": ["egress"],
            "messages": _DELIVER,
            "key_exprs": [keys.all],
        },
    ]
    subjects: list[dict[str, Any]] = [{"id": "nodes", "usernames": graph.names}]
    policies: list[dict[str, Any]] = [{"rules": ["read the run", "receive the run"], "subjects": ["nodes"]}]
    for spec in graph.nodes:
        node, puts, served = spec.name, list(spec.puts), list(spec.serves)
        own: list[str] = []
        if puts:
            rules.append(
                {
                    "id": f"{node} puts",
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": ["put"],
                    "key_exprs": puts,
                }
            )
            own.append(f"{node} puts")
        if served:
            rules.append(
                {
                    "id": f"{node} serves",
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": ["declare_queryable", "reply"],
                    "key_exprs": served,
                }
            )
            own.append(f"{node} serves")
        rules.append(
            {
                "id": f"{node} token",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["liveliness_token"],
                "key_exprs": [keys.alive(node), *spec.tokens],
            }
        )
        own.append(f"{node} token")
        subjects.append({"id": node, "usernames": [node]})
        policies.append({"rules": own, "subjects": [node]})
    if graph.ros2 is not None:
        _ros_rules(graph, rules, subjects, policies)
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _ros_rules(graph: RunGraph, rules: list, subjects: list, policies: list) -> None:
    """The ROS side: the bridge hears and is heard in its domain; ROS clients read it, put commands.

    The bridge (a node, its puts above) also subscribes in the domain (commands from ROS) and
    gets what the router delivers there; a ROS client (:attr:`RosAccess.client`) reads the
    domain's keys and tokens, declares tokens of its own and puts only the commands.
    """
    ros = graph.ros2
    assert ros is not None
    domain = [ros.keys, ros.caches, ros.tokens]
    rules.append(
        {
            "id": "ros read",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": _READ,
            "key_exprs": domain,
        }
    )
    rules.append(
        {
            "id": "ros receive",
            "permission": "allow",
            "flows": ["egress"],
            "messages": _DELIVER,
            "key_exprs": domain,
        }
    )
    # the bridge, and the controller nodes that take their robot's commands from ROS
    bridge = [n.name for n in graph.nodes if n.kind == "ros2"] + [f"controller-{r}" for r in ros.driven]
    subjects.append({"id": "ros bridge", "usernames": bridge})
    policies.append({"rules": ["ros read", "ros receive"], "subjects": ["ros bridge"]})
    own = ["ros read", "ros receive", "ros client token"]
    rules.append(
        {
            "id": "ros client token",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["liveliness_token"],
            "key_exprs": [ros.tokens],
        }
    )
    if ros.commands:
        rules.append(
            {
                "id": "ros client commands",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": list(ros.commands),
            }
        )
        own.append("ros client commands")
    subjects.append({"id": ros.client, "usernames": [ros.client]})
    policies.append({"rules": own, "subjects": [ros.client]})


class RunAuth:
    """A run's credentials: one random password per node, and the router's dictionary.

    ``folder`` is made with mode 0700 (its files 0600); :meth:`remove` deletes it.
    """

    def __init__(self, folder: Path, nodes: list[str]) -> None:
        self.folder = Path(folder)
        if self.folder.exists():
            shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, mode=0o700)
        os.chmod(self.folder, 0o700)  # whatever the umask did
        self.nodes = list(nodes)
        self.router_user = "router"
        self.router_password = secrets.token_urlsafe(24)
        lines = []
        for node in self.nodes:
            password = secrets.token_urlsafe(24)
            self._write(self.path(node), json.dumps({"user": node, "password": password}))
            lines.append(f"{node}:{password}")
        self._write(self.dictionary, "\n".join(lines) + "\n")

    @staticmethod
    def _write(path: Path, text: str) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)

    def path(self, node: str) -> Path:
        """The credential file of ``node``."""
        return credential_file(self.folder, node)

    @property
    def dictionary(self) -> Path:
        """The router's ``user:password`` dictionary file."""
        return self.folder / "router.dict"

    def router_auth(self) -> dict[str, str]:
        """The router's ``transport/auth/usrpwd`` section."""
        return {
            "user": self.router_user,
            "password": self.router_password,
            "dictionary_file": str(self.dictionary),
        }

    def remove(self) -> None:
        """Delete the folder and everything in it."""
        shutil.rmtree(self.folder, ignore_errors=True)


def credential_file(folder: Path, node: str) -> Path:
    """The credential file of ``node`` in a run's auth folder."""
    return folder / f"{node}.json"


def read_credential(source: str | Path, node: str) -> dict[str, str]:
    """``{"user", "password"}`` of ``node``: ``source`` is its file, or a run's auth folder."""
    path = Path(source)
    if path.is_dir():
        path = credential_file(path, node)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise UsageError(f"--auth: cannot read {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError:
        raise UsageError(f"--auth: {path} is not JSON") from None
    if not (
        isinstance(data, dict) and isinstance(data.get("user"), str) and isinstance(data.get("password"), str)
    ):
        raise UsageError(f'--auth: {path} must hold {{"user": ..., "password": ...}}')
    return {"user": data["user"], "password": data["password"]}
