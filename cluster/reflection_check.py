"""A generic gRPC client against the broker, the way Postman or grpcurl use it: discover
the services through reflection (grpcio-reflection speaks v1alpha), build the request type
from the descriptors the server sends, call PolicyFetch.List and Trajectories.Stats with
no generated code, and check grpc.health.v1. With a CA file and a token file, it speaks
TLS (verifying the broker against the CA) and sends the token; it also checks that a call
without the token is refused with UNAUTHENTICATED.

    python cluster/reflection_check.py 127.0.0.1:50051 [ca.pem admin.token]

Prints what it found; exits 1 with the reason when anything is missing."""
import sys

import grpc
from google.protobuf import descriptor_pool, message_factory
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

WANTED = {"gallop.v1.Trajectories", "gallop.v1.PolicyFetch", "grpc.health.v1.Health"}


def call(channel, pool, service, method, metadata=()):
    """Unary call by name: request and response types come from reflection."""
    m = pool.FindServiceByName(service).FindMethodByName(method)
    req_cls = message_factory.GetMessageClass(m.input_type)
    resp_cls = message_factory.GetMessageClass(m.output_type)
    rpc = channel.unary_unary(f"/{service}/{method}", request_serializer=lambda r: r.SerializeToString(), response_deserializer=resp_cls.FromString)
    return rpc(req_cls(), timeout=10, metadata=metadata)


def main(target, ca=None, token_file=None):
    if ca:
        creds = grpc.ssl_channel_credentials(root_certificates=open(ca, "rb").read())
        channel = grpc.secure_channel(target, creds)
        token = open(token_file).read().strip()
        metadata = (("authorization", f"Bearer {token}"),)
    else:
        channel = grpc.insecure_channel(target)
        metadata = ()
    grpc.channel_ready_future(channel).result(timeout=20)
    db = ProtoReflectionDescriptorDatabase(channel)
    services = set(db.get_services())
    print("reflection (v1alpha) lists:", ", ".join(sorted(services)))
    missing = WANTED - services
    if missing:
        sys.exit(f"missing services: {sorted(missing)}")
    pool = descriptor_pool.DescriptorPool(db)
    listed = call(channel, pool, "gallop.v1.PolicyFetch", "List", metadata)
    print(f"PolicyFetch.List: {len(listed.policies)} versions")
    if metadata:
        try:
            call(channel, pool, "gallop.v1.PolicyFetch", "List")
            sys.exit("PolicyFetch.List without a token was answered")
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.UNAUTHENTICATED:
                sys.exit(f"PolicyFetch.List without a token: {e.code()}, expected UNAUTHENTICATED")
            print(f"TLS verified against {ca}; without the token: {e.code().name} ({e.details()})")
    stats = call(channel, pool, "gallop.v1.Trajectories", "Stats", metadata)
    print(f"Trajectories.Stats: chunks_accepted {stats.chunks_accepted}, latest_version {stats.latest_version}")
    status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10).status
    print("grpc.health.v1:", health_pb2.HealthCheckResponse.ServingStatus.Name(status))
    if status != health_pb2.HealthCheckResponse.SERVING:
        sys.exit("broker is not SERVING")


if __name__ == "__main__":
    main(*(sys.argv[1:] or ["127.0.0.1:50051"]))
