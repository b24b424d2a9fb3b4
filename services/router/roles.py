"""Who may send what through the router (docs/architecture.md): one `Role` per service of `hfmpc.common.topics.SERVICES`, its
key expressions rendered from the topic table, and the ACL items it needs as a Zenoh client.

A role lists what it publishes (put), holds (liveliness tokens), serves (queryables and their replies), reads
(subscribers), watches (liveliness subscribers) and asks (queries). A `Principal` is one Zenoh user: a role of
one vehicle (`planner@cf1`) for the roles that act for one vehicle, or the role itself for the fleet's roles (the
field service, the motion-capture bridge, recorder, viz, operator). Its keys name its own vehicle, or `*` for a
fleet role, and its own service name, so that `planner@cf1` may put `hfmpc/cf1/planner/candidate` but neither
`hfmpc/cf2/planner/candidate` nor `hfmpc/cf1/validator/status`. Field ids are `*` chunks. `check_roles` ties the
table to `hfmpc.common.topics.TOPICS`: every topic has an owner, every role is a known service, every key is a
topic's.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from hfmpc.common.errors import InputError
from hfmpc.common.topics import RECORD_ALL, SERVICES, TOPICS

ALL_KEYS = RECORD_ALL           # "hfmpc/**"
# A client's declared publisher sends only after the router has told it about a matching subscriber, and a declared
# querier only after it heard of a matching queryable; the router passes on the subscriber's own key expression
# (e.g. the recorder's `hfmpc/**`), so every role must be allowed to see every declaration under `hfmpc/**`
# (measured: allowed `t/a` only, a declared publisher on `t/a` sent nothing; without declare_queryable a declared
# querier got no reply, `session.get` did). Declarations carry no data.
SEE_DECLARATIONS = ("declare_subscriber", "declare_queryable")


@dataclass(frozen=True)
class Role:
    name: str
    publishes: tuple[str, ...] = ()     # topic names, kind "publish"
    serves: tuple[str, ...] = ()        # topic names, kind "query"
    reads: tuple[str, ...] = ()         # topic names, or ALL_KEYS
    asks: tuple[str, ...] = ()          # topic names, kind "query"
    watches_all: bool = False           # liveliness subscriber on hfmpc/** (history included)
    alive: bool = True                  # publishes its own status and holds its own liveliness token
    per_vehicle: bool = False           # one user per vehicle, whose keys name that vehicle only


@dataclass(frozen=True)
class Principal:
    """One Zenoh user: `role` for one `vehicle`, or for every vehicle (`vehicle` None: a fleet role)."""
    role: str
    vehicle: str | None = None

    @property
    def user(self) -> str:
        return self.role if self.vehicle is None else f"{self.role}@{self.vehicle}"


ROLES: dict[str, Role] = {r.name: r for r in (
    Role("field", serves=("field_query", "field_info", "field_build", "map_current"), reads=("map_update",),
         asks=("map_current",)),
    Role("planner", publishes=("candidate",), serves=("map_current",),
         reads=("pose", "accepted", "verdict", "goal", "map_update"),
         asks=("field_query", "field_info", "field_build", "map_current"), per_vehicle=True),
    Role("validator", publishes=("verdict", "accepted"), serves=("map_current",),
         reads=("candidate", "pose", "map_update"), asks=("map_current",), per_vehicle=True),
    Role("crazyflie", publishes=("setpoint",), reads=("accepted", "pose"), per_vehicle=True),
    Role("mocap_sim", publishes=("pose",), per_vehicle=True),     # simulates one vehicle and its capture
    # The bridge publishes every rigid body of the capture system: one user for the fleet.
    Role("mocap", publishes=("pose",)),
    Role("recorder", reads=(ALL_KEYS,), watches_all=True),
    # Read-only: subscribes and queries, holds no token, publishes nothing (not even its status).
    Role("viz", reads=(ALL_KEYS,), asks=("field_info", "field_query"), watches_all=True, alive=False),
    # The launcher and the operator's tools: watch everything, send goals and map changes.
    Role("operator", publishes=("goal", "map_update"), reads=(ALL_KEYS,),
         asks=("field_info", "field_build", "map_current"), watches_all=True,
         alive=False),
)}

# Where the processes of a two-host deployment run (deploy/README.md): the vehicle side (lab PC with the radio and
# the motion-capture bridge) has its own router, so that the streamer keeps its poses when the uplink drops; a
# black-box recorder may run there too. Everything else runs on the ground.
VEHICLE_SIDE = ("crazyflie", "mocap_sim", "mocap", "recorder")
GROUND_SIDE = tuple(r for r in ROLES if r not in ("crazyflie", "mocap_sim", "mocap"))


def principals(roles: Sequence[str], vehicles: Sequence[str]) -> list[Principal]:
    """The users of `roles` in a deployment of `vehicles`: one per vehicle for a per-vehicle role, else one."""
    found = []
    for name in roles:
        if name not in ROLES:
            raise InputError("role", name, f"unknown role (known: {', '.join(ROLES)})")
        found += [Principal(name, v) for v in vehicles] if ROLES[name].per_vehicle else [Principal(name)]
    return found


def key_of(topic_name: str, role: str, vehicle: str | None = None) -> str:
    """The key expression of `topic_name` for `role` of `vehicle`: that vehicle (or `*` for every vehicle), the
    role's name for `{service}`, `*` for a field id."""
    if topic_name == ALL_KEYS:
        return ALL_KEYS
    topic = TOPICS.get(topic_name)
    if topic is None:
        raise InputError("topic", topic_name, f"unknown topic (known: {', '.join(TOPICS)})")
    ids = {p: "*" for p in topic.placeholders}
    if "service" in ids:
        ids["service"] = role
    if "vehicle" in ids and vehicle is not None:
        ids["vehicle"] = vehicle
    return topic.key_template.format(**ids)


@dataclass(frozen=True)
class AclItem:
    """One permission: `flow` ("ingress" = from the client to the router, "egress" = to it), messages, keys."""
    flow: str
    messages: tuple[str, ...]
    keys: tuple[str, ...]


def client_items(principal: Principal) -> list[AclItem]:
    """Everything `principal` needs as a client of the router (deny by default otherwise)."""
    role, name, vehicle = ROLES[principal.role], principal.role, principal.vehicle
    own = [key_of(t, name, vehicle) for t in role.publishes]
    if role.alive:
        own.append(key_of("status", name, vehicle))
    served = [key_of(t, name, vehicle) for t in role.serves]
    reads = [key_of(t, name, vehicle) for t in role.reads]
    asks = [key_of(t, name, vehicle) for t in role.asks]
    items = [AclItem("egress", SEE_DECLARATIONS, (ALL_KEYS,))]
    if own:
        items.append(AclItem("ingress", ("put",), tuple(own)))
    if role.alive:
        items.append(AclItem("ingress", ("liveliness_token",), (key_of("alive", name, vehicle),)))
    if served:
        items += [AclItem("ingress", ("declare_queryable", "reply"), tuple(served)),
                  AclItem("egress", ("query",), tuple(served))]
    if reads:
        items += [AclItem("ingress", ("declare_subscriber",), tuple(reads)),
                  AclItem("egress", ("put",), tuple(reads))]
    if asks:
        items += [AclItem("ingress", ("query",), tuple(asks)), AclItem("egress", ("reply",), tuple(asks))]
    if role.watches_all:    # history=True needs neither liveliness_query nor reply (measured)
        items += [AclItem("ingress", ("declare_liveliness_subscriber",), (ALL_KEYS,)),
                  AclItem("egress", ("liveliness_token",), (ALL_KEYS,))]
    return items


def link_items(near: Sequence[Principal], far: Sequence[Principal]) -> list[AclItem]:
    """What a router may exchange with another router that serves the users `far`, when it serves `near` itself:
    in, whatever a far client may send; out, whatever a near client may send (the routers forward for them)."""
    items = []
    for flow, users in (("ingress", far), ("egress", near)):
        for principal in users:
            items += [AclItem(flow, i.messages, i.keys) for i in client_items(principal) if i.flow == "ingress"]
    return items


def check_roles() -> None:
    """The role table against the topic table: raises InputError naming the first mismatch."""
    if set(ROLES) != set(SERVICES):
        raise InputError("ROLES", sorted(ROLES), f"must be exactly the services {sorted(SERVICES)}")
    kinds = {"publishes": "publish", "serves": "query", "asks": "query"}
    for role in ROLES.values():
        for attribute, kind in kinds.items():
            for name in getattr(role, attribute):
                if name not in TOPICS or TOPICS[name].kind != kind:
                    raise InputError(f"{role.name}.{attribute}", name, f"must name a topic of kind {kind!r}")
        for name in role.reads:
            if name != ALL_KEYS and (name not in TOPICS or TOPICS[name].kind != "publish"):
                raise InputError(f"{role.name}.reads", name, "must name a published topic or hfmpc/**")
    published = {t for r in ROLES.values() for t in r.publishes} | {"status"}
    served = {t for r in ROLES.values() for t in r.serves}
    for topic in TOPICS.values():
        owned = {"publish": published, "query": served, "liveliness": {"alive"}}[topic.kind]
        if topic.name not in owned:
            raise InputError("TOPICS", topic.name, "no role publishes or serves this topic")
    for side in (VEHICLE_SIDE, GROUND_SIDE):
        unknown = set(side) - set(ROLES)
        if unknown:
            raise InputError("side", sorted(unknown), "unknown roles")
