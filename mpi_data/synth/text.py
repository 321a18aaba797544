"""Narrations with their expected cleaned captions, verbs and nouns (written by hand, not computed)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Narration:
    text: str  # narration exactly as annotated
    caption: str  # expected cleaned caption
    verb: str  # structured verb (taxonomy string)
    freeform_verb: str
    noun: str  # structured noun of the object of change
    freeform_noun: str
    tool_noun: str | None = None
    tool_freeform: str | None = None


PLAIN: tuple[Narration, ...] = (
    Narration(
        "#C C picks up the knife from the table", "picks up the knife from the table",
        "take_(pick,_grab,_get)", "pick up", "knife_(knife,_machete)", "knife",
    ),
    Narration(
        "#C C opens the drawer", "opens the drawer",
        "open_(open,_unbutton,_unzip)", "open", "drawer_(drawer)", "drawer",
    ),
    Narration(
        "#C C puts the cup on the shelf", "puts the cup on the shelf",
        "put_(place,_leave,_drop)", "put", "cup_(cup,_mug,_tumbler)", "cup",
    ),
    Narration(
        "#C C closes the lid of the bottle", "closes the lid of the bottle",
        "close_(close,_shut)", "close", "lid_(cap,_cover,_lid)", "lid",
    ),
    Narration(
        "#C C cuts the onion with the knife", "cuts the onion with the knife",
        "cut_(cut,_chop,_slice)", "cut", "onion_(onion,_scallion)", "onion", "knife_(knife,_machete)", "knife",
    ),
    Narration(
        "#C C wipes the table with a cloth", "wipes the table with a cloth",
        "wipe_(wipe,_clean,_scrub)", "wipe", "table_(table,_desk)", "table", "cloth_(cloth,_rag,_towel)", "cloth",
    ),
    Narration(
        "#C C pours water into the bowl", "pours water into the bowl",
        "pour_(pour,_drip)", "pour", "bowl_(bowl,_basin)", "bowl", "jug_(jug,_pitcher)", "jug",
    ),
    Narration(
        "#C C tightens the screw with the screwdriver", "tightens the screw with the screwdriver",
        "screw_(screw,_tighten)", "tighten", "screw_(screw,_bolt)", "screw", "screwdriver_(screwdriver)", "screwdriver",
    ),
    Narration(
        "#C C takes the spoon from the bowl", "takes the spoon from the bowl",
        "take_(pick,_grab,_get)", "take", "spoon_(spoon,_ladle)", "spoon",
    ),
    Narration(
        "#C C places the cutting board on the counter", "places the cutting board on the counter",
        "put_(place,_leave,_drop)", "place", "board_(board,_cutting_board)", "cutting board",
    ),
    Narration(
        "#C C kneads the dough", "kneads the dough",
        "knead_(knead,_squeeze)", "knead", "dough_(dough,_batter)", "dough",
    ),
    Narration(
        "#C C puts the lid on the pot.", "puts the lid on the pot",
        "put_(place,_leave,_drop)", "put", "lid_(cap,_cover,_lid)", "lid",
    ),
    Narration(
        "#C C drops the cloth in the sink", "drops the cloth in the sink",
        "put_(place,_leave,_drop)", "drop", "cloth_(cloth,_rag,_towel)", "cloth",
    ),
)

OTHER_PERSON = Narration(
    "#O man X hands the cup to C", "man X hands the cup to C",
    "give_(give,_hand,_pass)", "hand", "cup_(cup,_mug,_tumbler)", "cup",
)
UNSURE = Narration(
    "#C C picks up #unsure from the table", "picks up something from the table",
    "take_(pick,_grab,_get)", "pick up", "container_(container,_box,_case)", "container",
)
WHITESPACE = Narration(
    "#C C opens  the  fridge door.  ", "opens the fridge door",
    "open_(open,_unbutton,_unzip)", "open", "fridge_(fridge,_freezer)", "fridge door",
)
MULTI = Narration(
    "#C C lifts two bowls with two spatulas", "lifts two bowls with two spatulas",
    "lift_(lift,_raise)", "lift", "bowl_(bowl,_basin)", "bowl", "spatula_(spatula,_turner)", "spatula",
)
REJECTED = Narration(
    "#C C looks around the kitchen", "looks around the kitchen",
    "look_(look,_watch,_observe)", "look", "kitchen_(kitchen)", "kitchen",
)
REJECT_REASONS = ("Action is not visible in the video", "No state change happens", "video too blurry to annotate")
