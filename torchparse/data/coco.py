"""Key points in the COCO format (one example per annotated object)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .base import Example, JointDataset
from .images import read_rgb
from .parse import check_index
from .transforms import mirror_map_from_names

__all__ = ["CocoKeypoints"]


class CocoKeypoints(JointDataset):
    """Objects with key points from a COCO-format annotation file.

    One example per annotation of the chosen category that has at least one labelled key point
    (``iscrowd`` annotations are skipped), in file order. Key points are ``x, y, v`` triples in
    0-based pixels: ``labelled = v > 0``, ``visible = v == 2`` (``v = 1`` is labelled but
    occluded), joints ``nan`` where ``v = 0``. ``joint_names`` are the category's ``keypoints`` and
    ``mirror_map`` comes from their left/right words (:func:`mirror_map_from_names`).

    Args:
        image_dir: the folder of the images (``file_name`` is relative to it).
        annotation_file: the COCO ``.json`` file.
        category: the category's name or id; by default the file's only category.

    Attributes:
        category: the chosen category (its dict from the file).
        annotations: the annotations used, one per example.

    Raises:
        FileNotFoundError: naming a missing folder or file.
        ValueError: for a missing or ambiguous category, or malformed annotations.

    Examples:
        >>> import json, pathlib, tempfile
        >>> from torchparse.data import CocoKeypoints
        >>> cat = {"id": 1, "name": "cat", "keypoints": ["left_ear", "right_ear", "nose"]}
        >>> ann = {"id": 5, "image_id": 1, "category_id": 1, "keypoints": [3, 4, 2, 8, 4, 1, 0, 0, 0]}
        >>> coco = {"images": [{"id": 1, "file_name": "a.png"}], "annotations": [ann], "categories": [cat]}
        >>> with tempfile.TemporaryDirectory() as d:  # (images are read only by data[i])
        ...     _ = pathlib.Path(d, "a.json").write_text(json.dumps(coco))
        ...     data = CocoKeypoints(d, pathlib.Path(d, "a.json"))
        >>> len(data), data.names, data.joint_names, data.mirror_map
        (1, ['a.png'], ('left_ear', 'right_ear', 'nose'), (1, 0, 2))
    """

    def __init__(
        self, image_dir: str | os.PathLike, annotation_file: str | os.PathLike, category: str | int | None = None
    ) -> None:
        self.image_dir = Path(image_dir)
        self.annotation_file = Path(annotation_file)
        if not self.annotation_file.is_file():
            raise FileNotFoundError(f"COCO annotation file not found: {self.annotation_file}")
        if not self.image_dir.is_dir():
            raise FileNotFoundError(f"COCO image folder not found: {self.image_dir}")
        with open(self.annotation_file, encoding="utf-8") as f:
            data = json.load(f)
        src = self.annotation_file
        if not isinstance(data, dict) or not {"images", "annotations", "categories"} <= data.keys():
            raise ValueError(f"{src}: not a COCO annotation file (needs 'images', 'annotations', 'categories')")
        self.category = _choose_category(data["categories"], category, src)
        names = self.category.get("keypoints")
        if not names:
            raise ValueError(f"{src}: category {self.category.get('name')!r} has no 'keypoints'")
        self.joint_names = tuple(names)
        self.mirror_map = mirror_map_from_names(self.joint_names)
        files = {img["id"]: img["file_name"] for img in data["images"]}
        J = len(self.joint_names)
        self.annotations = []
        self._keypoints = []
        for ann in data["annotations"]:
            if ann.get("category_id") != self.category["id"] or ann.get("iscrowd", 0):
                continue
            kp = np.asarray(ann.get("keypoints") or [], dtype=np.float64)
            if kp.size == 0:
                continue
            if kp.shape != (3 * J,):
                raise ValueError(f"{src}: annotation {ann.get('id')} has {kp.size} keypoint values, expected {3 * J}")
            kp = kp.reshape(J, 3)
            if not np.isin(kp[:, 2], (0, 1, 2)).all():
                raise ValueError(f"{src}: annotation {ann.get('id')} has visibility flags other than 0, 1, 2")
            if not (kp[:, 2] > 0).any():
                continue
            if ann.get("image_id") not in files:
                raise ValueError(f"{src}: annotation {ann.get('id')} refers to unknown image {ann.get('image_id')}")
            self.annotations.append(ann)
            self._keypoints.append(kp)
        self.names = [files[ann["image_id"]] for ann in self.annotations]

    def __len__(self) -> int:
        return len(self.annotations)

    def __getitem__(self, index: int) -> Example:
        i = check_index(index, len(self))
        ann, kp = self.annotations[i], self._keypoints[i]
        labelled = kp[:, 2] > 0
        joints = kp[:, :2].copy()
        joints[~labelled] = np.nan
        return Example(
            image=read_rgb(self.image_dir / self.names[i]),
            joints=joints,
            visible=kp[:, 2] == 2,
            labelled=labelled,
            name=self.names[i],
            meta={"annotation_id": ann.get("id"), "image_id": ann["image_id"], "bbox": ann.get("bbox")},
        )


def _choose_category(categories: list[dict], category: str | int | None, src: Path) -> dict:
    listing = ", ".join(f"{c.get('id')}: {c.get('name')!r}" for c in categories) or "none"
    if category is None:
        if len(categories) != 1:
            raise ValueError(f"{src} has {len(categories)} categories ({listing}); choose one with category=")
        return categories[0]
    key = "name" if isinstance(category, str) else "id"
    found = [c for c in categories if c.get(key) == category]
    if not found:
        raise ValueError(f"{src}: no category with {key} {category!r}; the file has {listing}")
    return found[0]
