"""Record a survey from a Spot robot as a folder that ``vat import spot`` reads.

    python tools/spot_capture.py ROBOT_IP captures/ [--rate 1.5] [--count 300]
    vat import spot captures/ WORKSPACE

Each capture asks the robot's image service for the ring of cameras at once (default the
five body fisheye cameras; ``--sources`` for others) and writes the reply, a
``bosdyn.api.image_pb2.GetImageResponse`` with every image's pixels, intrinsics and
``transforms_snapshot``, to ``captures/NNNNNN.pb``.  Walk or drive the robot along the
containers while it runs; stop with Ctrl-C.  Credentials come from bosdyn-client's usual
``BOSDYN_CLIENT_USERNAME`` / ``BOSDYN_CLIENT_PASSWORD`` or a prompt.

It needs a robot on the network and was not run here (there is none): it is written
against bosdyn-client 5.2's API (``create_standard_sdk``, ``ImageClient.get_image``,
``build_image_request``); ``vat import spot`` itself is tested on ImageResponses built with
bosdyn-api (``tests/test_import_spot.py``).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

SOURCES = ["left_fisheye_image", "frontleft_fisheye_image", "frontright_fisheye_image",
           "right_fisheye_image", "back_fisheye_image"]


def main(argv=None) -> int:
    import bosdyn.client
    import bosdyn.client.util
    from bosdyn.api import image_pb2
    from bosdyn.client.image import ImageClient, build_image_request

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("hostname", help="the robot's address")
    p.add_argument("out", help="folder for the .pb files (created; must be new or empty)")
    p.add_argument("--sources", nargs="+", default=SOURCES, help="image sources, in the order c0 c1 c2 c3 c4")
    p.add_argument("--rate", type=float, default=1.5, help="captures per second (default 1.5)")
    p.add_argument("--count", type=int, default=0, help="stop after this many captures (default: until Ctrl-C)")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality percent (default 90)")
    args = p.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if any(out.iterdir()):
        print(f"spot_capture: {out} is not empty", file=sys.stderr)
        return 2
    sdk = bosdyn.client.create_standard_sdk("vat-spot-capture")
    robot = sdk.create_robot(args.hostname)
    bosdyn.client.util.authenticate(robot)
    robot.time_sync.wait_for_sync()
    images = robot.ensure_client(ImageClient.default_service_name)
    requests = [build_image_request(s, quality_percent=args.quality, image_format=image_pb2.Image.FORMAT_JPEG)
                for s in args.sources]
    n = 0
    try:
        while not args.count or n < args.count:
            t0 = time.monotonic()
            responses = images.get_image(requests)
            msg = image_pb2.GetImageResponse(image_responses=responses)
            tmp = out / f".{n:06d}.pb.tmp"
            tmp.write_bytes(msg.SerializeToString())
            tmp.rename(out / f"{n:06d}.pb")
            n += 1
            print(f"\rspot_capture: {n} captures", end="", flush=True)
            time.sleep(max(0.0, 1.0 / args.rate - (time.monotonic() - t0)))
    except KeyboardInterrupt:
        pass
    print(f"\nspot_capture: {n} captures in {out}; next: vat import spot {out} WORKSPACE")
    return 0


if __name__ == "__main__":
    sys.exit(main())
