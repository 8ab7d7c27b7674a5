"""Who may call each route: the declared access policy, one line per route of the REST API.

The routes enforce these rules themselves (``deps`` for the role, ``access`` for a study's rows);
this table is what they promise. ``tests/backend/test_authorisation_matrix.py`` calls every route
of the OpenAPI spec as each kind of caller and checks the answer against its line here, and a route
without a line fails that test. docs/api.md's "who" column is generated from this table
(``python -m backend.api.policy``).

Callers, as the matrix test plays them against one study's data:
- ``anonymous``: no login at all (a guest account, ``POST /auth/guest``, is a participant);
- ``participant``: the participant whose booking, queue place, session and grasps the rows are;
- ``other participant``: any other participant;
- ``owner`` and ``member``: the study's owner and a researcher the owner added;
- ``other researcher``: a researcher of another study: that study's rows answer 404, as if they did
  not exist;
- ``admin``;
- ``robot``: the bridge of the robot the rows were recorded on (its robot token), and ``other robot``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Final

ANONYMOUS, PARTICIPANT, OTHER_PARTICIPANT = "anonymous", "participant", "other participant"
OWNER, MEMBER, OTHER_RESEARCHER, ADMIN = "owner", "member", "other researcher", "admin"
ROBOT, OTHER_ROBOT = "robot", "other robot"
CALLERS: Final = (ANONYMOUS, PARTICIPANT, OTHER_PARTICIPANT, OWNER, MEMBER, OTHER_RESEARCHER, ADMIN, ROBOT, OTHER_ROBOT)
USERS: Final = frozenset({PARTICIPANT, OTHER_PARTICIPANT, OWNER, MEMBER, OTHER_RESEARCHER, ADMIN})
STUDY_STAFF: Final = frozenset({OWNER, MEMBER, ADMIN})


@dataclass(frozen=True)
class Policy:
    """Who may call a route on one study's data (``allowed``), in words for the docs (``who``)."""

    who: str
    allowed: frozenset[str]
    #: whether a caller of the same kind as an allowed one is refused as if the rows did not exist
    #: (another participant's session, another researcher's study): 404, not 403
    rows_of_one: bool = True


PUBLIC = Policy("anyone, no login", frozenset(CALLERS))
SIGNED_IN = Policy("any signed-in user, for their own account or what is open to all", USERS)
OWN_OR_STAFF = Policy("the participant whose row it is, the study's staff, admins", frozenset({PARTICIPANT, *STUDY_STAFF}))
TAKING_PART = Policy("the study's participants (a booking, queue place or session), its staff, admins",
                     frozenset({PARTICIPANT, *STUDY_STAFF}), rows_of_one=False)
RESEARCHER = Policy("researchers and admins (each sees their own studies' rows)", frozenset({OWNER, MEMBER, OTHER_RESEARCHER, ADMIN}))
STAFF = Policy("the study's staff (owner, members), admins", STUDY_STAFF)
STAFF_BY_BODY = Policy("the staff of the study named in the body, admins (admins alone over every study's data)",
                       STUDY_STAFF)
OWNER_ONLY = Policy("the study's owner, admins", frozenset({OWNER, ADMIN}))
ADMIN_ONLY = Policy("admins", frozenset({ADMIN}))
ANY_ROBOT = Policy("a robot's bridge (robot token), for that robot", frozenset({ROBOT, OTHER_ROBOT}))
THE_ROBOT = Policy("the robot's bridge whose row it is (robot token)", frozenset({ROBOT}))
ROBOT_OR_STAFF = Policy("the robot's bridge (robot token); the study's staff and admins for corrections",
                        frozenset({ROBOT, *STUDY_STAFF}))
ROBOT_OR_OWN = Policy("the robot's bridge whose record it is, the session's participant, the study's staff, admins",
                      frozenset({ROBOT, PARTICIPANT, *STUDY_STAFF}))

API = "/api/v1"
POLICIES: Final[dict[tuple[str, str], Policy]] = {
    ("POST", "/auth/register"): PUBLIC,
    ("POST", "/auth/login"): PUBLIC,
    ("POST", "/auth/guest"): PUBLIC,
    ("POST", "/auth/logout"): SIGNED_IN,
    ("GET", "/users/me"): SIGNED_IN,
    ("PATCH", "/users/me"): SIGNED_IN,
    ("GET", "/users"): ADMIN_ONLY,
    ("PATCH", "/users/{user_id}"): ADMIN_ONLY,
    ("GET", "/robots"): RESEARCHER,
    ("POST", "/robots"): ADMIN_ONLY,
    ("GET", "/robots/health"): RESEARCHER,
    ("GET", "/robots/{robot_id}"): RESEARCHER,
    ("PATCH", "/robots/{robot_id}"): ADMIN_ONLY,
    ("POST", "/robots/{robot_id}/credentials"): ADMIN_ONLY,
    ("GET", "/robot/session"): ANY_ROBOT,
    ("GET", "/robot/grants/{rand}"): THE_ROBOT,
    ("POST", "/robot/grants/watch"): ANY_ROBOT,
    ("POST", "/robot/heartbeat"): ANY_ROBOT,
    ("GET", "/studies"): SIGNED_IN,
    ("POST", "/studies"): RESEARCHER,
    ("GET", "/studies/{study_id}"): Policy("any participant (studies are listed to all); the study's staff, admins",
                                           frozenset({PARTICIPANT, OTHER_PARTICIPANT, *STUDY_STAFF})),
    ("PATCH", "/studies/{study_id}"): STAFF,
    ("DELETE", "/studies/{study_id}"): STAFF,
    ("GET", "/studies/{study_id}/members"): STAFF,
    ("POST", "/studies/{study_id}/members"): OWNER_ONLY,
    ("DELETE", "/studies/{study_id}/members/{user_id}"): OWNER_ONLY,
    ("GET", "/studies/{study_id}/conditions"): Policy("any participant; the study's staff, admins",
                                                      frozenset({PARTICIPANT, OTHER_PARTICIPANT, *STUDY_STAFF})),
    ("POST", "/studies/{study_id}/conditions"): STAFF,
    ("DELETE", "/studies/{study_id}/conditions/{condition_id}"): STAFF,
    ("POST", "/studies/{study_id}/slots"): STAFF,
    ("GET", "/studies/{study_id}/slots"): Policy("any participant (without who booked); the study's staff, admins",
                                                 frozenset({PARTICIPANT, OTHER_PARTICIPANT, *STUDY_STAFF})),
    ("DELETE", "/slots/{slot_id}"): STAFF,
    ("POST", "/slots/{slot_id}/book"): Policy("any participant", frozenset({PARTICIPANT, OTHER_PARTICIPANT, *STUDY_STAFF})),
    ("GET", "/appointments"): SIGNED_IN,
    ("GET", "/appointments/{appointment_id}"): OWN_OR_STAFF,
    ("DELETE", "/appointments/{appointment_id}"): OWN_OR_STAFF,
    ("POST", "/appointments/{appointment_id}/begin"): Policy("the participant whose appointment it is",
                                                            frozenset({PARTICIPANT})),
    ("POST", "/studies/{study_id}/join"): Policy("any participant", frozenset({PARTICIPANT, OTHER_PARTICIPANT, *STUDY_STAFF})),
    ("GET", "/studies/{study_id}/queue/me"): SIGNED_IN,
    ("DELETE", "/studies/{study_id}/queue/me"): SIGNED_IN,
    ("GET", "/studies/{study_id}/queue"): STAFF,
    ("GET", "/studies/{study_id}/queue/events"): SIGNED_IN,
    ("GET", "/sessions"): SIGNED_IN,
    ("GET", "/sessions/{session_id}"): OWN_OR_STAFF,
    ("POST", "/sessions/{session_id}/end"): OWN_OR_STAFF,
    ("POST", "/sessions/{session_id}/watch"): STAFF,
    ("POST", "/sessions/{session_id}/logs"): Policy("the session's participant and its robot's bridge",
                                                   frozenset({PARTICIPANT, ROBOT})),
    ("GET", "/sessions/{session_id}/logs"): OWN_OR_STAFF,
    ("POST", "/grasps"): ANY_ROBOT,
    ("GET", "/grasps"): SIGNED_IN,
    ("GET", "/grasps/{grasp_id}"): OWN_OR_STAFF,
    ("PATCH", "/grasps/{grasp_id}"): ROBOT_OR_OWN,
    ("GET", "/grasps/{grasp_id}/cloud.pcd"): OWN_OR_STAFF,
    ("GET", "/grasps/{grasp_id}/cloud.ply"): OWN_OR_STAFF,
    ("GET", "/objects"): RESEARCHER,
    ("POST", "/objects"): STAFF_BY_BODY,
    ("GET", "/objects/{object_id}"): STAFF,
    ("PUT", "/objects/{object_id}"): STAFF,
    ("DELETE", "/objects/{object_id}"): STAFF,
    ("POST", "/model-builds"): STAFF_BY_BODY,
    ("GET", "/jobs/{job_id}"): STAFF,
    ("GET", "/models"): RESEARCHER,
    ("GET", "/models/{model_id}"): STAFF,
    ("POST", "/models/{model_id}/grasp-outcomes"): ROBOT_OR_STAFF,
    ("GET", "/models/{model_id}/cloud.ply"): STAFF,
    ("POST", "/recognitions"): SIGNED_IN,
    ("POST", "/evaluations"): STAFF_BY_BODY,
    ("GET", "/evaluations/{job_id}"): STAFF,
    ("GET", "/merges"): RESEARCHER,
    ("GET", "/merges/{candidate_id}"): STAFF,
    ("GET", "/merges/{candidate_id}/cloud.ply"): STAFF,
    ("PUT", "/merges/{candidate_id}/verdict"): STAFF,
    ("DELETE", "/merges/{candidate_id}/verdict"): STAFF,
    ("GET", "/merge-classifiers"): RESEARCHER,
    ("POST", "/merge-classifiers"): STAFF_BY_BODY,
    ("GET", "/merge-classifiers/default"): RESEARCHER,
    ("POST", "/merge-classifiers/default/activate"): RESEARCHER,
    ("GET", "/merge-classifiers/{classifier_id}"): STAFF,
    ("POST", "/merge-classifiers/{classifier_id}/activate"): STAFF,
    ("GET", "/studies/{study_id}/export.csv"): STAFF,
    ("GET", "/studies/{study_id}/dataset.zip"): STAFF,
    ("GET", "/studies/{study_id}/labels"): STAFF,
    ("POST", "/studies/{study_id}/labels/assign"): STAFF,
    ("GET", "/studies/{study_id}/objects/agreement"): STAFF,
    ("GET", "/studies/{study_id}/report"): STAFF,
    ("GET", "/studies/{study_id}/wanted"): TAKING_PART,
    ("GET", "/health"): PUBLIC,
}


def policy_for(method: str, path: str) -> Policy | None:
    """The declared policy of a route (``path`` as the OpenAPI spec writes it, with or without /api/v1)."""
    return POLICIES.get((method.upper(), path.removeprefix(API)))


def markdown_table() -> str:
    """docs/api.md's table of routes and who may call them."""
    lines = ["| method | route | who |", "|---|---|---|"]
    for (method, path), policy in POLICIES.items():
        lines.append(f"| {method} | `{API}{path}` | {policy.who} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(markdown_table())
