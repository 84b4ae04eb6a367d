"""A subscriber that knows nothing of this package: zenoh, msgpack and schemas/json only.

Usage: python external_subscriber.py ENDPOINT KEY SCHEMA_JSON N
Prints one JSON line per decoded DetectionSet; exits 0 after N valid messages.
"""

import json
import sys
import threading

import msgpack
import zenoh

TYPES = {
    "integer": int,
    "number": (int, float),
    "string": str,
    "array": list,
    "object": dict,
    "boolean": bool,
}


def check(value, schema, defs, where):
    """A JSON-Schema subset: $ref, anyOf, type, required, properties, additionalProperties,
    items, prefixItems, const."""
    if "$ref" in schema:
        return check(value, defs[schema["$ref"].split("/")[-1]], defs, where)
    if "anyOf" in schema:
        errors = [check(value, s, defs, where) for s in schema["anyOf"]]
        return None if None in errors else errors[0]
    if "const" in schema and value != schema["const"]:
        return f"{where}: expected {schema['const']!r}"
    t = schema.get("type")
    if t == "null":
        return None if value is None else f"{where}: expected null"
    if t and not isinstance(value, TYPES[t]):
        return f"{where}: expected {t}, got {type(value).__name__}"
    if t == "object":
        for req in schema.get("required", []):
            if req not in value:
                return f"{where}: missing {req}"
        for k, v in value.items():
            sub = schema.get("properties", {}).get(k, schema.get("additionalProperties"))
            if sub is None or sub is False:
                return f"{where}: unknown field {k}"
            if sub is True:
                continue
            err = check(v, sub, defs, f"{where}.{k}")
            if err:
                return err
    if t == "array" and "items" in schema:
        for i, v in enumerate(value):
            err = check(v, schema["items"], defs, f"{where}[{i}]")
            if err:
                return err
    if t == "array" and "prefixItems" in schema:
        for i, (v, s) in enumerate(zip(value, schema["prefixItems"], strict=False)):
            err = check(v, s, defs, f"{where}[{i}]")
            if err:
                return err
    return None


def main():
    endpoint, key, schema_path, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    with open(schema_path) as fh:
        schema = json.load(fh)
    defs = schema.get("$defs", {})
    done = threading.Event()
    count = [0]

    def on_sample(sample):
        msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        err = check(msg, schema, defs, "DetectionSet")
        if err:
            print(json.dumps({"error": err}), flush=True)
            return
        labels = [d["label"] for d in msg["detections"]]
        print(json.dumps({"seq": msg["seq"], "labels": labels}), flush=True)
        count[0] += 1
        if count[0] >= n:
            done.set()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    session = zenoh.open(conf)
    sub = session.declare_subscriber(key, on_sample)
    ok = done.wait(60)
    sub.undeclare()
    session.close()
    mine = sorted(m for m in sys.modules if m.split(".")[0] == "wheelchair_perception")
    print(json.dumps({"own_modules_imported": mine}), flush=True)
    sys.exit(0 if ok and not mine else 1)


if __name__ == "__main__":
    main()
