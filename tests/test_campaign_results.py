"""The campaigns' typed results, read back from their documents as untrusted input: the
committed campaigns read whole, and every malformed field is one error naming the file
and the field."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from cageverify.campaign.results import AdversarialCampaign, NaturalisticCampaign, NcapCampaign
from cageverify.errors import InputError

REPO = Path(__file__).resolve().parents[1]


def test_the_committed_campaigns_read_as_typed_results() -> None:
    nat = NaturalisticCampaign.read(REPO / "campaigns" / "sc-nat-caged")
    assert [p.label for p in nat.policies] == ["ddpg_sc/seed0"] and nat.policies[0].cage_enabled
    assert nat.policies[0].collisions == 0 and nat.policies[0].audit_traces == 120
    adv = AdversarialCampaign.read(REPO / "campaigns" / "sc-adv")
    assert adv.rows and all(len(r.collisions) == r.adversaries for r in adv.rows)
    ncap = NcapCampaign.read(REPO / "campaigns" / "sc-ncap")
    assert set(ncap.policies["ddpg_sc/seed0"]) == {"cage_on", "cage_off"}


def _doc(name: str) -> dict[str, Any]:
    return json.loads((REPO / "campaigns" / name).read_text(encoding="utf-8"))


@pytest.mark.parametrize("edit,field", [
    (lambda d: d["policies"][0].pop("episodes"), "policies[0].episodes"),
    (lambda d: d["policies"][0]["metrics"].update(collisions=-1), "policies[0].metrics.collisions"),
    (lambda d: d["policies"][0]["metrics"].update(min_th_s="1.5"), "policies[0].metrics.min_th_s"),
    (lambda d: d["policies"][0].update(cage_enabled="yes"), "policies[0].cage_enabled"),
    (lambda d: d["policies"][0].update(audit=[]), "policies[0].audit"),
    (lambda d: d.update(policies={}), "policies"),
    (lambda d: d.update(spec={"sha256": 7}), "spec.sha256"),
])
def test_a_malformed_naturalistic_table_names_the_field(edit, field) -> None:  # type: ignore[no-untyped-def]
    doc = copy.deepcopy(_doc("sc-nat-caged/table.json"))
    edit(doc)
    with pytest.raises(InputError) as e:
        NaturalisticCampaign.of(doc, "campaigns/x/table.json")
    assert e.value.source == "campaigns/x/table.json" and e.value.field == field


@pytest.mark.parametrize("edit,field", [
    (lambda d: d["rows"][0].update(collisions=[0, True, 0]), "rows[0].collisions"),
    (lambda d: d["rows"][0].update(min_th_s=float("inf")), "rows[0].min_th_s"),
    (lambda d: d["rows"][0].pop("label"), "rows[0].label"),
    (lambda d: d.update(config={"cage_enabled": 1}), "config.cage_enabled"),
    (lambda d: d.update(figures="a.png"), "figures"),
])
def test_a_malformed_adversarial_result_names_the_field(edit, field) -> None:  # type: ignore[no-untyped-def]
    doc = copy.deepcopy(_doc("sc-adv/adversarial.json"))
    edit(doc)
    with pytest.raises(InputError) as e:
        AdversarialCampaign.of(doc, "adv.json")
    assert e.value.field == field


@pytest.mark.parametrize("edit,field", [
    (lambda d: d["policies"]["ddpg_sc/seed0"].update(cage_sideways=[]), "policies.ddpg_sc/seed0.cage_sideways"),
    (lambda d: d["policies"]["ddpg_sc/seed0"]["cage_on"][0].update(impact=0), "policies.ddpg_sc/seed0.cage_on[0].impact"),
    (lambda d: d["policies"]["ddpg_sc/seed0"]["cage_on"][0].pop("impact_speed_kmh"),
     "policies.ddpg_sc/seed0.cage_on[0].impact_speed_kmh"),
    (lambda d: d.update(policies=[]), "policies"),
])
def test_a_malformed_ncap_result_names_the_field(edit, field) -> None:  # type: ignore[no-untyped-def]
    doc = copy.deepcopy(_doc("sc-ncap/ncap.json"))
    edit(doc)
    with pytest.raises(InputError) as e:
        NcapCampaign.of(doc, "ncap.json")
    assert e.value.field == field


def test_a_missing_or_unreadable_document_is_bad_input(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file: not a naturalistic campaign table"):
        NaturalisticCampaign.read(tmp_path)
    (tmp_path / "ncap.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="the document must be an object"):
        NcapCampaign.read(tmp_path)
    (tmp_path / "adversarial.json").write_text("{nope")
    with pytest.raises(InputError, match="not a readable adversarial campaign result"):
        AdversarialCampaign.read(tmp_path)
