"""The crowd's label noise model and the study plan: seeded, documented, every kind of noise reachable."""

from __future__ import annotations

import random
from collections import Counter

import pytest

from crowdgrasp.study.crowd_labels import NOISE, PLAIN_NAMES, SYNONYMS, CrowdLabeller, plural, typo
from crowdgrasp.study.simulate import plan


def test_the_same_seed_writes_the_same_labels() -> None:
    first, second = CrowdLabeller(7), CrowdLabeller(7)
    assert [first.label("apple") for _ in range(50)] == [second.label("apple") for _ in range(50)]
    other, again = CrowdLabeller(8), CrowdLabeller(7)
    assert [other.label("apple").text for _ in range(50)] != [again.label("apple").text for _ in range(50)]


def test_each_kind_of_noise_comes_about_as_often_as_documented() -> None:
    labeller = CrowdLabeller(3)
    labels = [labeller.label("glue stick") for _ in range(4000)]
    counts = Counter(label.kind for label in labels)
    assert set(counts) == set(NOISE)
    for kind, share in NOISE.items():
        assert abs(counts[kind] / len(labels) - share) < 0.025, (kind, counts[kind])
    by_kind = {kind: {label.text for label in labels if label.kind == kind} for kind in NOISE}
    assert by_kind["clean"] == {"glue stick"}
    assert by_kind["empty"] == {""}
    assert by_kind["plural"] == {"glue sticks"}
    assert by_kind["synonym"] <= set(SYNONYMS["glue stick"])
    assert "glue stick" not in by_kind["wrong"] and by_kind["wrong"] <= set(SYNONYMS)
    assert {text.strip().lower() for text in by_kind["case"]} == {"glue stick"}
    assert all(text != "glue stick" and text[0] == "g" for text in by_kind["typo"])


def test_plurals_and_typos_are_as_people_make_them() -> None:
    assert [plural(n) for n in ("apple", "sugar box", "glass", "battery")] == ["apples", "sugar boxes", "glasses", "batteries"]
    rng = random.Random(0)
    for _ in range(200):
        slip = typo("banana", rng)
        assert slip != "banana" and slip.startswith("b") and abs(len(slip) - 6) <= 1


def test_every_object_of_the_simulated_robot_has_a_name_and_synonyms() -> None:
    from robot_bridge.config import DEFAULT_OBJECTS

    assert set(PLAIN_NAMES) == set(DEFAULT_OBJECTS)
    assert all(SYNONYMS[name] for name in PLAIN_NAMES.values())


@pytest.mark.parametrize(("participants", "minutes", "robots", "session", "bookers"), [
    (10, 5, 1, 1, 2),  # more people than robot time: short sessions, the queue takes the second half
    (10, 5, 2, 1, 4),
    (2, 2, 1, 1, 1),
    (3, 60, 1, 10, 2),  # long studies: sessions of at most ten minutes
])
def test_the_plan_shares_the_robots_time(participants: int, minutes: int, robots: int, session: int, bookers: int) -> None:
    the_plan = plan(participants, minutes, robots, seed=0)
    assert (the_plan.session_minutes, the_plan.bookers) == (session, bookers)
    # the booked slots all lie in the first half of the time, leaving the robots to the queue afterwards
    assert the_plan.bookers <= max(1, (minutes // 2) // session) * robots
