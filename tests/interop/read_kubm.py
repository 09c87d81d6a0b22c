"""Reads a kubm recording with the official Python MCAP stack and decodes every message.

Usage: python3 read_kubm.py FILE.mcap
Prints one JSON object: message counts per topic, schema names, the first joint
state, the first tracked points, the metadata record names and the profile.
Exits non-zero if any message fails to decode.
"""

import json
import sys

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes JSON channels (kubm's stored runs) into dicts."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json":
            return lambda data: json.loads(data)
        return None


def main(path):
    counts = {}
    schemas = {}
    first = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        header = reader.get_header()
        metadata = [m.name for m in reader.iter_metadata()]
        stats = reader.get_summary().statistics
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            if message.log_time == 0:
                raise SystemExit(f"{channel.topic}: message with log_time 0")
            stamp = decoded.header.stamp if hasattr(decoded, "header") and not isinstance(decoded, dict) else None
            if stamp is not None and stamp.sec * 1_000_000_000 + stamp.nanosec != message.log_time:
                raise SystemExit(f"{channel.topic}: log_time differs from header stamp")
            if channel.topic not in first:
                if schema.name == "sensor_msgs/msg/JointState":
                    first[channel.topic] = {"name": list(decoded.name), "position": list(decoded.position)}
                elif schema.name == "kubm_msgs/msg/TrackedPoints":
                    first[channel.topic] = {
                        "x_px": list(decoded.x_px[:4]),
                        "y_px": list(decoded.y_px[:4]),
                        "visible": [bool(v) for v in decoded.visible[:4]],
                        "n": len(decoded.x_px),
                    }
                elif schema.name == "sensor_msgs/msg/CompressedImage":
                    first[channel.topic] = {"format": decoded.format, "bytes": len(decoded.data),
                                            "png": bytes(decoded.data[:4]) == b"\x89PNG"}
                elif schema.name == "sensor_msgs/msg/CameraInfo":
                    first[channel.topic] = {"width": decoded.width, "height": decoded.height, "k": list(decoded.k)}
                elif schema.name == "foxglove_msgs/msg/ImageAnnotations":
                    first[channel.topic] = {"points": len(decoded.points[0].points), "type": decoded.points[0].type,
                                            "sets": [[p.type, len(p.points)] for p in decoded.points]}
                elif schema.name == "kubm.StoredRun":
                    monitor = decoded["monitor"]
                    first[channel.topic] = {"version": decoded["version"], "closed_loop": decoded["closed_loop"],
                                            "threshold": decoded["threshold"], "steps": len(monitor["steps"]),
                                            "plans": len(monitor["plans"]), "replans": len(monitor["replans"]),
                                            "predicted_steps": len(decoded["predicted_px"]),
                                            "encoding": channel.message_encoding,
                                            "schema_encoding": schema.encoding}
                elif schema.name == "kubm_msgs/msg/MonitorState":
                    first[channel.topic] = {"has_error": bool(decoded.has_error), "error": decoded.error,
                                            "threshold": decoded.threshold, "visible": decoded.visible}
            if schema.name == "kubm_msgs/msg/MonitorState" and decoded.triggered:
                counts["triggered"] = counts.get("triggered", 0) + 1
    print(json.dumps({
        "profile": header.profile,
        "counts": counts,
        "schemas": schemas,
        "first": first,
        "metadata": metadata,
        "message_count": stats.message_count if stats else None,
    }))


if __name__ == "__main__":
    main(sys.argv[1])
