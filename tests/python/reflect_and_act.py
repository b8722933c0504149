"""A third-party gRPC client that knows nothing of sweep's .proto: it
discovers the services by reflection (v1alpha, as grpcio-reflection
speaks it), checks health, builds Act's messages from the reflected
descriptors and calls Act. Prints one JSON document.

    python3 tests/python/reflect_and_act.py HOST:PORT CHANNEL
"""

import json
import sys

import grpc
from google.protobuf import descriptor_pool, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)


def unary(channel, pool, service, method):
    """A callable for service/method whose messages come from reflection."""
    described = pool.FindServiceByName(service).FindMethodByName(method)
    request_class = message_factory.GetMessageClass(described.input_type)
    response_class = message_factory.GetMessageClass(described.output_type)
    call = channel.unary_unary(
        f"/{service}/{method}",
        request_serializer=request_class.SerializeToString,
        response_deserializer=response_class.FromString,
    )
    return lambda **fields: call(request_class(**fields), timeout=10)


def main() -> None:
    address, channel_name = sys.argv[1], sys.argv[2]
    channel = grpc.insecure_channel(address)
    reflection = ProtoReflectionDescriptorDatabase(channel)
    services = sorted(reflection.get_services())
    pool = descriptor_pool.DescriptorPool(reflection)
    health = unary(channel, pool, "grpc.health.v1.Health", "Check")(service="")
    act = unary(channel, pool, "sweep.v1.PolicyService", "Act")
    response = act(
        channel=channel_name, rows=["###", "#.#", "###"], positions=[{"x": 1, "y": 0}], agent=0, greedy=True, seed=7
    )
    print(
        json.dumps(
            {
                "services": services,
                "health": health.DESCRIPTOR.fields_by_name["status"].enum_type.values_by_number[health.status].name,
                "action": response.action,
                "probabilities": list(response.probabilities),
            }
        )
    )


if __name__ == "__main__":
    main()
