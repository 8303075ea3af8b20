"""The Zenoh key-expression layout, in one place.

========================================  =============================================
key                                       what
========================================  =============================================
``thmas/<system>/gw/<gw>/telemetry``      per step (or every n-th), binary, schema 1
``thmas/<system>/gw/<gw>/telemetry/json`` the same for humans, every n-th sample, JSON
``thmas/<system>/gw/<gw>/events``         module lost / rejoined, commands, bus errors
``thmas/<system>/gw/<gw>/cmd``            supervisor commands (JSON, schema 1)
``thmas/<system>/gw/<gw>/ack``            a command applied (with its step) or refused
``thmas/<system>/gw/<gw>/status``         queryable: status and the resolved config
``thmas/<system>/gw/<gw>/alive``          liveliness token of a gateway
``thmas/<system>/supervisor/alive``       liveliness token of the supervisor
``thmas/<system>/recorder/alive``         liveliness token of a recorder
========================================  =============================================
"""

from dataclasses import dataclass

ROOT = "thmas"


@dataclass(frozen=True)
class GatewayKeys:
    system: str
    gateway: str

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.system}/gw/{self.gateway}"

    @property
    def telemetry(self) -> str:
        return f"{self.base}/telemetry"

    @property
    def telemetry_json(self) -> str:
        return f"{self.base}/telemetry/json"

    @property
    def events(self) -> str:
        return f"{self.base}/events"

    @property
    def cmd(self) -> str:
        return f"{self.base}/cmd"

    @property
    def ack(self) -> str:
        return f"{self.base}/ack"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def alive(self) -> str:
        return f"{self.base}/alive"


@dataclass(frozen=True)
class SystemKeys:
    system: str

    def gateway(self, name: str) -> GatewayKeys:
        return GatewayKeys(self.system, name)

    @property
    def everything(self) -> str:
        """Every key of the system."""
        return f"{ROOT}/{self.system}/**"

    @property
    def all_published(self) -> list[str]:
        """Every gateway's telemetry (binary and JSON), events and acks."""
        gw = f"{ROOT}/{self.system}/gw/*"
        return [f"{gw}/telemetry", f"{gw}/telemetry/json", f"{gw}/events", f"{gw}/ack"]

    @property
    def all_status(self) -> str:
        """Every gateway's status queryable."""
        return f"{ROOT}/{self.system}/gw/*/status"

    @property
    def all_commands(self) -> str:
        """Every gateway's command key (what access control guards)."""
        return f"{ROOT}/{self.system}/gw/*/cmd"

    @property
    def all_acks(self) -> str:
        return f"{ROOT}/{self.system}/gw/*/ack"

    @property
    def all_events(self) -> str:
        return f"{ROOT}/{self.system}/gw/*/events"

    @property
    def all_telemetry(self) -> str:
        return f"{ROOT}/{self.system}/gw/*/telemetry"

    @property
    def gateways_alive(self) -> str:
        return f"{ROOT}/{self.system}/gw/*/alive"

    @property
    def supervisor_alive(self) -> str:
        return f"{ROOT}/{self.system}/supervisor/alive"

    @property
    def recorder_alive(self) -> str:
        return f"{ROOT}/{self.system}/recorder/alive"

    @staticmethod
    def gateway_of(key: str) -> str:
        """The gateway name in a ``thmas/<system>/gw/<gw>/...`` key."""
        return key.split("/")[3]
