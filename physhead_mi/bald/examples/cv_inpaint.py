"""A ``command`` hair remover: OpenCV inpainting (Telea) of the hair mask, dilated.

    python -m physhead_mi.bald.examples.cv_inpaint IMAGE HAIR_MASK OUTPUT [RADIUS] [DILATE]

Scene: ``<remover type="command">`` with args ``{python}``, ``-m``,
``physhead_mi.bald.examples.cv_inpaint``, ``{image}``, ``{hair_mask}``, ``{output}``.
"""

import sys

import cv2
import numpy as np


def main(argv) -> int:
    if len(argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    image = cv2.imread(argv[0], cv2.IMREAD_COLOR)
    mask = cv2.imread(argv[1], cv2.IMREAD_GRAYSCALE)
    if image is None or mask is None:
        print(f"cannot read {argv[0]} or {argv[1]}", file=sys.stderr)
        return 1
    radius = float(argv[3]) if len(argv) > 3 else 3.0
    grow = int(argv[4]) if len(argv) > 4 else 1
    m = (mask > 0).astype(np.uint8)
    if grow > 0:
        m = cv2.dilate(m, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    cv2.imwrite(argv[2], cv2.inpaint(image, m * 255, radius, cv2.INPAINT_TELEA))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
