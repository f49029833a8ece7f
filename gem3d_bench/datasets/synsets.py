"""ShapeNetCore v2 synset ids and the category names used by 3DILG/3DShape2VecSet/GEM3D."""
from __future__ import annotations

from ..errors import UserError

SYNSETS: dict[str, str] = {
    "02691156": "airplane", "02747177": "trash bin", "02773838": "bag", "02801938": "basket",
    "02808440": "bathtub", "02818832": "bed", "02828884": "bench", "02843684": "birdhouse",
    "02871439": "bookshelf", "02876657": "bottle", "02880940": "bowl", "02924116": "bus",
    "02933112": "cabinet", "02942699": "camera", "02946921": "can", "02954340": "cap",
    "02958343": "car", "02992529": "cellphone", "03001627": "chair", "03046257": "clock",
    "03085013": "keyboard", "03207941": "dishwasher", "03211117": "display", "03261776": "earphone",
    "03325088": "faucet", "03337140": "file cabinet", "03467517": "guitar", "03513137": "helmet",
    "03593526": "jar", "03624134": "knife", "03636649": "lamp", "03642806": "laptop",
    "03691459": "speaker", "03710193": "mailbox", "03759954": "microphone", "03761084": "microwave",
    "03790512": "motorbike", "03797390": "mug", "03928116": "piano", "03938244": "pillow",
    "03948459": "pistol", "03991062": "flowerpot", "04004475": "printer", "04074963": "remote",
    "04090263": "rifle", "04099429": "rocket", "04225987": "skateboard", "04256520": "sofa",
    "04330267": "stove", "04379243": "table", "04401088": "telephone", "04460130": "tower",
    "04468005": "train", "04530566": "watercraft", "04554684": "washer",
}
NAME_TO_SYNSET: dict[str, str] = {v: k for k, v in SYNSETS.items()}
# other names people use for the same synsets
ALIASES: dict[str, str] = {
    "ashcan": "02747177", "trashcan": "02747177", "trash_bin": "02747177", "monitor": "03211117",
    "loudspeaker": "03691459", "vessel": "04530566", "boat": "04530566", "pot": "03991062",
    "file_cabinet": "03337140", "remote control": "04074963", "remote_control": "04074963",
    "motorcycle": "03790512", "phone": "04401088", "couch": "04256520", "plane": "02691156",
    "display monitor": "03211117", "cellular telephone": "02992529",
}

# The 10 largest ShapeNet categories, as evaluated in GEM3D (Tables 1-2).
LARGEST_10 = ["table", "car", "chair", "airplane", "sofa", "rifle", "lamp", "watercraft", "bench", "speaker"]


def resolve_category(name_or_id: str) -> tuple[str, str]:
    """Return (synset, name) for a synset id or a category name (case-insensitive).

    Raises UserError (a ValueError) listing the known names for an unknown category.
    """
    key = name_or_id.strip()
    if key in SYNSETS:
        return key, SYNSETS[key]
    low = key.lower()
    syn = NAME_TO_SYNSET.get(low) or ALIASES.get(low) or NAME_TO_SYNSET.get(low.replace("_", " "))
    if syn is None:
        raise UserError(f"unknown ShapeNet category {name_or_id!r}; known: {', '.join(sorted(NAME_TO_SYNSET))}")
    return syn, SYNSETS[syn]
