"""Generated protobuf and gRPC stubs of `abpolicy.v1` (proto/abpolicy/v1/policy.proto).

Do not edit `policy_pb2*.py*` by hand: `python python/scripts/gen_proto.py` regenerates them and
`--check` fails when they are stale. Application code should use `abpolicy.client` rather than
these wire types.
"""
