"""Narrations with their expected cleaned captions, verbs and nouns (written by hand, not computed), and what the
caption's words look like in the pixels: the noun fixes the object's colour and shape, the verb the kind of motion
(every narration of an action with boxes has an entry in LOOKS and MOTIONS)."""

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


@dataclass(frozen=True)
class Look:
    """How an object of change with this structured noun is drawn."""

    slot: int  # BASE_PALETTE index of its colour (0..4; hands and tools own the others)
    aspect: tuple[float, float]  # (width, height) relative to the object's base size


@dataclass(frozen=True)
class Motion:
    """What a verb does to the object between its contact and post frames (the whole path)."""

    direction: tuple[float, float]  # (dx, dy) of the box's travel, unit-ish; y grows downwards
    scale: tuple[float, float]  # final (width, height) over the initial ones


TALL, WIDE, SQUARE = (0.6, 1.0), (1.0, 0.6), (0.85, 0.85)
LOOKS: dict[str, Look] = {
    "knife_(knife,_machete)": Look(0, TALL),
    "drawer_(drawer)": Look(1, WIDE),
    "cup_(cup,_mug,_tumbler)": Look(2, TALL),
    "lid_(cap,_cover,_lid)": Look(3, SQUARE),
    "onion_(onion,_scallion)": Look(4, SQUARE),
    "table_(table,_desk)": Look(0, WIDE),
    "bowl_(bowl,_basin)": Look(2, WIDE),
    "screw_(screw,_bolt)": Look(1, TALL),
    "spoon_(spoon,_ladle)": Look(4, TALL),
    "board_(board,_cutting_board)": Look(3, WIDE),
    "dough_(dough,_batter)": Look(0, SQUARE),
    "cloth_(cloth,_rag,_towel)": Look(4, WIDE),
    "container_(container,_box,_case)": Look(1, SQUARE),
    "fridge_(fridge,_freezer)": Look(3, TALL),
}
MOTIONS: dict[str, Motion] = {
    "take_(pick,_grab,_get)": Motion((0.0, -1.0), (1.0, 1.0)),      # lifted: up
    "put_(place,_leave,_drop)": Motion((0.0, 1.0), (1.0, 1.0)),     # set down: down
    "open_(open,_unbutton,_unzip)": Motion((1.0, 0.0), (1.4, 1.0)),  # slides right and widens
    "close_(close,_shut)": Motion((-1.0, 0.0), (0.7, 1.0)),        # slides left and narrows
    "cut_(cut,_chop,_slice)": Motion((0.7, 0.7), (1.0, 0.7)),       # down-right, flattened
    "wipe_(wipe,_clean,_scrub)": Motion((-1.0, 0.0), (1.0, 1.0)),   # pushed left
    "pour_(pour,_drip)": Motion((0.7, -0.7), (1.0, 1.0)),           # tipped up-right
    "screw_(screw,_tighten)": Motion((-0.7, -0.7), (0.8, 0.8)),     # up-left, shrinking
    "knead_(knead,_squeeze)": Motion((0.0, 1.0), (1.3, 0.7)),       # squashed: down, wider and flatter
    "give_(give,_hand,_pass)": Motion((1.0, 0.0), (1.0, 1.0)),      # handed over: right
    "lift_(lift,_raise)": Motion((0.0, -1.0), (1.0, 1.0)),          # up
}
