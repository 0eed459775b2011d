"""The ``freepush.v1`` proto package: ``freepush_pb2`` (messages) and
``freepush_pb2_grpc`` (the ``FreePush`` stub), generated from
``proto/freepush/v1/freepush.proto`` when the package is built."""
