"""Who may do what on a run's mesh: Zenoh's ``access_control`` rules, generated from the roster.

Every router of a secure run carries these rules (Zenoh enforces them where a node attaches);
a node is known by the common name of its certificate (``experiments.fleet.certs``: CN = node name),
and everything not granted below is denied. Denied traffic is dropped silently by Zenoh: the
sender gets no error, the receiver gets nothing. Keys are those of ``common.keys``, all under
``swarmtrack/<run>``.

============  ==============================================================================
node          may
============  ==============================================================================
``uav_i``     put ``agent/uav_i/share`` and ``agent/uav_i/cmd`` (its own keys only: no agent
              can speak for another, nor as the world or the operator) and ``edges/uav_i`` (its
              edge counters); hold the token ``alive/uav_i``; serve ``agent/uav_i/map``
              (the map queryable: receive its queries, send its replies);
              subscribe to its own ``world/sense/uav_i``, every ``agent/*/share`` (peers'
              shares), ``mission/weights`` and ``faults``; watch ``alive/*`` (the wait rule);
              query ``agent/*/map`` (a late joiner or restarted agent recovers a peer's map).
              It can NOT read ``world/truth`` (an agent never sees ground truth), another
              agent's Sense or Cmd, or edges.
``world``     put ``world/sense/*``, ``world/truth`` and ``edges/world``; subscribe to
              ``agent/*/cmd``; watch ``alive/*`` (the roster). The only node that can send a
              Sense (and so a ``final`` flag) or Truth.
``operator``  put ``mission/weights`` and ``faults`` (``swarmtrack inject``: the only nodes
              besides the launcher that can); read everything of the run (truth too: inject
              learns the current step from it), query every ``map``, watch ``alive/*``.
``launcher``  as the operator (a test's or fault script's step hook puts faults and weights
              through it); it asks every agent for its final map.
``recorder``  read everything of the run, query every ``map``, watch ``alive/*``; put nothing.
``router``    everything under the run's prefix, both ways: another router of the fleet
              carries its own clients' traffic and enforces these rules on them itself
              (so a router's key is the fleet's most precious one).
============  ==============================================================================

How the operations map to Zenoh's messages (ACL flows are seen from the router: ``ingress``
is what the node sends to the router, ``egress`` what the router sends to the node):

- publish a key: ``put`` ingress, and ``declare_subscriber`` egress on the whole run
  (``match``): a Zenoh 1.10 client sends a put only where it knows of a matching
  subscriber (write-side filtering, ``Publisher.matching_status``), and Zenoh checks that
  declaration against the SUBSCRIBER's key expression (``agent/*/share``, the recorder's
  ``swarmtrack/<run>/**``), which no narrower rule includes (measured: with a rule on the
  publisher's own key only, nothing was sent). A node so learns which key expressions others
  subscribe to, never data;
- subscribe: ``declare_subscriber`` ingress, ``put`` egress (the samples);
- serve a queryable: ``declare_queryable`` ingress, ``query`` egress, ``reply`` ingress;
- query (``session.get``): ``query`` ingress, ``reply`` egress (a get is sent whether or not
  the querier knows of a queryable: measured, no ``declare_queryable`` egress needed);
- hold a liveliness token: ``liveliness_token`` ingress;
- watch liveliness (a liveliness subscriber with history, or a liveliness get):
  ``declare_liveliness_subscriber`` and ``liveliness_query`` ingress, ``liveliness_token``
  egress (the tokens).

Only links that end at a router carrying the rules are checked: in a secure run every node
connects as a client of such a router (a direct peer-to-peer link between two nodes would
bypass them).

Limits (:func:`limits`, carried by the same routers): every key a node may put is rate-limited
at the router's ingress (Zenoh's ``downsampling``: a put on that key closer than
``1 / freq`` to the last one let through from the same link is dropped) and every kind is
size-limited there (``low_pass_filter``: a payload over the codec's cap of its kind is dropped
before it is routed to anyone). The state of a rate limit is Zenoh's per link and per key:
another node's traffic on its own keys never counts against it, and a node's own puts within
the rate are never cut. Zenoh 1.10 has no limit per certificate: a stolen key that opens
several links gets the rate once per link, and what passes the limit still lands at the
receivers in the queue of the sender its header claims (``common.session.SenderQueues``).

``delete`` is granted to nobody (no node deletes). Zenoh matches a declaration against the
rules by inclusion: an agent declaring a subscriber on ``swarmtrack/<run>/**`` is refused,
not narrowed. There is no templating in Zenoh's rules, so there is one subject, one policy
and a few rules per node.
"""

from __future__ import annotations

from typing import Iterable

from common import keys
from common.codec import SIZE_CAPS
from common.edges import EDGES_CAP

FLEET_NODES = ("world", "operator", "recorder", "launcher", "router")

_PUBLISH = (("put", "ingress"),)
_MATCH = (("declare_subscriber", "egress"),)
_SUBSCRIBE = (("declare_subscriber", "ingress"), ("put", "egress"))
_SERVE = (("declare_queryable", "ingress"), ("query", "egress"), ("reply", "ingress"))
_QUERY = (("query", "ingress"), ("reply", "egress"))
_TOKEN = (("liveliness_token", "ingress"),)
_WATCH = (("declare_liveliness_subscriber", "ingress"), ("liveliness_query", "ingress"),
          ("liveliness_token", "egress"))
_ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
OPERATIONS = {"publish": _PUBLISH, "match": _MATCH, "subscribe": _SUBSCRIBE, "serve": _SERVE, "query": _QUERY,
              "token": _TOKEN, "watch": _WATCH}


def grants(run: str, agent_ids: Iterable[str]) -> dict[str, list[tuple[str, str]]]:
    """``{node: [(operation, key_expr), ...]}``: what each node may do (module docstring);
    ``operation`` is a key of :data:`OPERATIONS`."""
    ids = check_roster(agent_ids)
    p = keys.run_prefix(run)
    all_maps, all_senses = f"{p}/agent/*/map", f"{p}/world/sense/*"  # no such helpers in common.keys
    match = ("match", keys.everything(run))
    watch = ("watch", keys.all_alive(run))
    reader = [("subscribe", keys.everything(run)), ("query", all_maps), watch]
    control = [match, ("publish", keys.mission_weights(run)), ("publish", keys.faults(run))]
    out: dict[str, list[tuple[str, str]]] = {}
    for a in ids:
        out[a] = [match, ("publish", keys.share(run, a)), ("publish", keys.cmd(run, a)),
                  ("publish", keys.edges(run, a)), ("token", keys.alive(run, a)), ("serve", keys.map_query(run, a)),
                  ("subscribe", keys.sense(run, a)), ("subscribe", keys.all_shares(run)),
                  ("subscribe", keys.mission_weights(run)), ("subscribe", keys.faults(run)), watch,
                  ("query", all_maps)]
    out["world"] = [match, ("publish", all_senses), ("publish", keys.truth(run)),
                    ("publish", keys.edges(run, "world")), ("subscribe", keys.all_cmds(run)), watch]
    out["operator"] = control + reader
    out["launcher"] = control + reader
    out["recorder"] = list(reader)
    return out


# puts per second a key takes from one link: two puts of one key from one node are a lockstep
# step apart (a round trip through the world and a core step: docs/zenoh.md, "Rate and size
# limits"), several times the interval this allows; control changes are rarer still
STEP_KEY_RATE_HZ = 4000.0
CONTROL_KEY_RATE_HZ = 100.0


def limits(run: str, agent_ids: Iterable[str]) -> dict[str, list[dict]]:
    """Zenoh's ``downsampling`` and ``low_pass_filter`` lists for a router of run ``run``
    (module docstring): ``{"downsampling": [...], "low_pass_filter": [...]}``, each to be
    inserted under its own key. One rate rule per key a node may put (a rule's state is one
    timestamp, so keys never share one), all at ingress; one size filter per kind's cap.
    """
    ids = check_roster(agent_ids)
    # edges records are not rate-limited: a node may put two within a millisecond (after its
    # last step and at its exit), and the summary keeps each node's fullest
    step_keys = [k for a in ids for k in (keys.share(run, a), keys.cmd(run, a), keys.sense(run, a))]
    step_keys.append(keys.truth(run))
    rules = [{"key_expr": k, "freq": STEP_KEY_RATE_HZ} for k in step_keys]
    rules += [{"key_expr": k, "freq": CONTROL_KEY_RATE_HZ} for k in (keys.mission_weights(run), keys.faults(run))]
    downsampling = [{"id": "puts", "messages": ["put"], "flows": ["ingress"], "rules": rules}]
    p = keys.run_prefix(run)
    by_kind = {"share": [keys.all_shares(run)], "cmd": [keys.all_cmds(run)], "sense": [f"{p}/world/sense/*"],
               "truth": [keys.truth(run)], "mission_weights": [keys.mission_weights(run)],
               "fault_change": [keys.faults(run)]}
    sizes: dict[int, list[str]] = {}
    for kind, exprs in by_kind.items():
        sizes.setdefault(SIZE_CAPS[kind], []).extend(exprs)
    sizes.setdefault(EDGES_CAP, []).append(f"{p}/edges/*")
    low_pass = [{"id": f"size-{cap}", "messages": ["put"], "flows": ["ingress"], "key_exprs": exprs,
                 "size_limit": cap} for cap, exprs in sorted(sizes.items())]
    low_pass.append({"id": "size-map", "messages": ["reply"], "flows": ["ingress"],
                     "key_exprs": [f"{p}/agent/*/map"], "size_limit": SIZE_CAPS["map"]})
    return {"downsampling": downsampling, "low_pass_filter": low_pass}


def check_roster(agent_ids: Iterable[str]) -> list[str]:
    """The agent ids as a list; ValueError naming them if one is invalid, listed twice or the
    name of a fleet node (:data:`FLEET_NODES`: a certificate's common name must say who it is)."""
    ids = [keys.validate_id(a, "agent id") for a in agent_ids]
    dupes = sorted({a for a in ids if ids.count(a) > 1})
    if dupes:
        raise ValueError(f"agent id(s) listed twice: {dupes}")
    clash = sorted(set(ids) & set(FLEET_NODES))
    if clash:
        raise ValueError(f"agent id(s) {clash} are names of fleet nodes {list(FLEET_NODES)}")
    return ids


def _rules_of(node: str, granted: list[tuple[str, str]]) -> list[dict]:
    """One rule per (message, flow) of a node: the key expressions granted for it."""
    by_message: dict[tuple[str, str], list[str]] = {}
    for op, key_expr in granted:
        for message, flow in OPERATIONS[op]:
            exprs = by_message.setdefault((message, flow), [])
            if key_expr not in exprs:
                exprs.append(key_expr)
    return [{"id": f"{node}.{message}.{flow}", "messages": [message], "flows": [flow], "permission": "allow",
             "key_exprs": exprs} for (message, flow), exprs in by_message.items()]


def access_control(run: str, agent_ids: Iterable[str]) -> dict:
    """Zenoh's ``access_control`` object for a router of run ``run`` with team ``agent_ids``.

    Default deny; one subject (by certificate common name), one policy and its rules per node
    (the agents, then ``world``, ``operator``, ``launcher``, ``recorder``, ``router``). Insert
    it with ``config.insert_json5("access_control", json.dumps(...))``.
    """
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    granted = grants(run, agent_ids)
    router = [{"id": "router.all", "messages": list(_ALL_MESSAGES), "flows": ["ingress", "egress"],
               "permission": "allow", "key_exprs": [keys.everything(run)]}]
    for node, node_rules in [*((n, _rules_of(n, g)) for n, g in granted.items()), ("router", router)]:
        rules += node_rules
        subjects.append({"id": f"{node}.subject", "cert_common_names": [node]})
        policies.append({"id": f"{node}.policy", "rules": [r["id"] for r in node_rules],
                         "subjects": [f"{node}.subject"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
