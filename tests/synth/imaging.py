"""Image round trips the synth tests share: the JPEG and centre-crop a shard image goes through."""

import cv2
import numpy as np


def jpeg_round_trip(img: np.ndarray, quality: int = 75) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def center_224(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    x0 = (w - h) // 2
    return cv2.resize(img[:, x0 : x0 + h], (224, 224), interpolation=cv2.INTER_AREA)
