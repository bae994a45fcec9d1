#!/usr/bin/env python3
"""Is a screenshot of the Rerun viewer more than a blank page?

Usage: check_screenshot.py SHOT.png
Prints JSON: size, the fraction of pixels that differ from the most common
colour (the background) by more than 24 levels, the number of distinct colours
(quantised to 4 bits per channel), and the luminance standard deviation.
"""
import json
import sys
from collections import Counter

from PIL import Image, ImageStat


def main() -> int:
    img = Image.open(sys.argv[1]).convert("RGB")
    small = img.resize((img.width // 2, img.height // 2))
    pixels = list(small.getdata())
    background, _ = Counter(pixels).most_common(1)[0]
    far = sum(1 for p in pixels if max(abs(a - b) for a, b in zip(p, background)) > 24)
    colours = {(r >> 4, g >> 4, b >> 4) for r, g, b in pixels}
    stddev = ImageStat.Stat(small.convert("L")).stddev[0]
    print(
        json.dumps(
            {
                "width": img.width,
                "height": img.height,
                "non_background_fraction": far / len(pixels),
                "distinct_colours": len(colours),
                "luminance_stddev": stddev,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
