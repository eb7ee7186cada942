"""`compensate import-bag`: a ROS 1 / ROS 2 bag (Image, Imu, JointState topics) as a EuRoC-layout log."""
from __future__ import annotations

import click


@click.command(name="import-bag")
@click.argument("bag", type=click.Path(exists=True), metavar="BAG")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="The log directory to write (EuRoC layout; replaced as a whole, atomically).")
@click.option("--image-topic", default=None, metavar="TOPIC",
              help="sensor_msgs/Image or CompressedImage topic (default: the only one in the bag).")
@click.option("--imu-topic", default=None, metavar="TOPIC", help="sensor_msgs/Imu topic (default: the only one).")
@click.option("--joints-topic", default=None, metavar="TOPIC",
              help="sensor_msgs/JointState topic (default: the only one; none: no joints/data.csv).")
@click.option("--camera-info-topic", default=None, metavar="TOPIC",
              help="sensor_msgs/CameraInfo topic for the intrinsics (default: the only one).")
@click.option("--camera-yaml", type=click.Path(exists=True, dir_okay=False), default=None, metavar="FILE",
              help="cam0/sensor.yaml from this EuRoC sensor.yaml or Kalibr camchain (T_cam_imu, timeshift_cam_imu); "
                   "overrides the CameraInfo topic.")
@click.option("--imu-yaml", type=click.Path(exists=True, dir_okay=False), default=None, metavar="FILE",
              help="imu0/sensor.yaml from this EuRoC sensor.yaml or Kalibr imu.yaml (noise densities, random walks, "
                   "rate).")
@click.option("--stamps", type=click.Choice(["header", "bag"]), default="header", show_default=True,
              help="header: the messages' header stamps (the sensors' clocks); bag: the bag's receive times.")
def command(bag, out_dir, image_topic, imu_topic, joints_topic, camera_info_topic, camera_yaml, imu_yaml, stamps):
    """Convert a ROS 1 (.bag file) or ROS 2 (its folder, with metadata.yaml) bag into the
    EuRoC layout that `compensate vio` and `fuse` read: cam0/data/*.png + cam0/data.csv (8-bit
    grey), imu0/data.csv, joints/data.csv, and the sensor.yaml files when their figures are
    known (a camera YAML or CameraInfo; an IMU YAML). A topic of each kind is found by its
    message type when it is the only one; messages whose stamp does not increase are dropped
    and counted.

    \b
    Example:
      compensate import-bag calib.bag --out log --camera-yaml camchain.yaml --imu-yaml imu.yaml
      compensate vio --log log --out log/vio
    """
    from compensation.io.bag import import_bag  # noqa: PLC0415
    from robots.io import atomic_directory, check_writable  # noqa: PLC0415

    check_writable(out_dir, directory=True)
    with atomic_directory(out_dir, replace=True, command="compensate import-bag") as stage:
        res = import_bag(bag, stage, image_topic=image_topic, imu_topic=imu_topic, joints_topic=joints_topic,
                         camera_info_topic=camera_info_topic, camera_yaml=camera_yaml, imu_yaml=imu_yaml,
                         stamps=stamps, progress=click.echo)
    for topic, n in res.dropped.items():
        click.echo(f"import-bag: {topic}: {n} messages dropped (stamp not increasing)", err=True)
    for note in res.notes:
        click.echo(f"import-bag: note: {note}", err=True)
    click.echo(f"import-bag: {bag} -> {out_dir}: {res.frames} images, {res.imu_samples} IMU samples, "
               f"{res.joint_samples} joint samples ({', '.join(f'{k}: {v}' for k, v in res.topics.items())})")
