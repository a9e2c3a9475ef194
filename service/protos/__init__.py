"""Generated gRPC stubs of ``protos/lasernet/v1/detector.proto`` (``python protos/generate.py``).

``detector_pb2`` holds the messages, ``detector_pb2_grpc`` the ``DetectorStub`` client and the
``DetectorServicer`` base with ``add_DetectorServicer_to_server``. Do not edit the generated files.
"""
