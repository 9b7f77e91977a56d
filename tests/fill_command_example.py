"""A tiny external hole-filling program for the `command` fill test (stands in for a RealFill-style model).

Usage: python fill_command_example.py IMAGE MASK OUTPUT [--fail]
Writes OUTPUT: IMAGE with every mask pixel (255) set to the mean colour of the non-mask pixels.
With --fail it prints a message on stderr and exits with status 3 without writing anything.
"""
import sys

import cv2
import numpy as np


def main(argv):
    if "--fail" in argv:
        print("fill_command_example: model weights not found (simulated failure)", file=sys.stderr)
        return 3
    image_path, mask_path, output_path = argv[:3]
    image = cv2.imread(image_path, cv2.IMREAD_COLOR)
    mask = cv2.imread(mask_path, cv2.IMREAD_GRAYSCALE) > 127
    out = image.copy()
    if (~mask).any():
        out[mask] = np.round(image[~mask].mean(axis=0)).astype(np.uint8)
    cv2.imwrite(output_path, out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
