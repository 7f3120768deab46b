"""Foxglove's protobuf schemas of the recording's views, as MCAP stores a protobuf
schema: a serialized ``google.protobuf.FileDescriptorSet`` of the message's file and
every file it imports, dependencies first (what Foxglove's own writers store).

Built from Foxglove's published definitions (the ``foxglove-schemas-protobuf``
package, 0.4.0) with::

    from google.protobuf.descriptor_pb2 import FileDescriptorProto, FileDescriptorSet

    def fds(desc):  # e.g. SceneUpdate.DESCRIPTOR
        out, seen = FileDescriptorSet(), set()
        def add(fd):
            for dep in fd.dependencies:
                add(dep)
            if fd.name not in seen:
                seen.add(fd.name)
                p = FileDescriptorProto()
                fd.CopyToProto(p)
                out.file.append(p)
        add(desc.file)
        return out.SerializeToString()

and kept here so that writing needs no protobuf package; the tests hold every message
these sets define against the published package's, field by field.
"""

import base64

_POSES_IN_FRAME = (
    "CmcKGWZveGdsb3ZlL1F1YXRlcm5pb24ucHJvdG8SCGZveGdsb3ZlIjgKClF1YXRlcm5pb24SCQoBeBgBIAEoARIJ"
    "CgF5GAIgASgBEgkKAXoYAyABKAESCQoBdxgEIAEoAWIGcHJvdG8zClYKFmZveGdsb3ZlL1ZlY3RvcjMucHJvdG8S"
    "CGZveGdsb3ZlIioKB1ZlY3RvcjMSCQoBeBgBIAEoARIJCgF5GAIgASgBEgkKAXoYAyABKAFiBnByb3RvMwqyAQoT"
    "Zm94Z2xvdmUvUG9zZS5wcm90bxIIZm94Z2xvdmUaGWZveGdsb3ZlL1F1YXRlcm5pb24ucHJvdG8aFmZveGdsb3Zl"
    "L1ZlY3RvcjMucHJvdG8iVgoEUG9zZRIjCghwb3NpdGlvbhgBIAEoCzIRLmZveGdsb3ZlLlZlY3RvcjMSKQoLb3Jp"
    "ZW50YXRpb24YAiABKAsyFC5mb3hnbG92ZS5RdWF0ZXJuaW9uYgZwcm90bzMK/wEKH2dvb2dsZS9wcm90b2J1Zi90"
    "aW1lc3RhbXAucHJvdG8SD2dvb2dsZS5wcm90b2J1ZiI7CglUaW1lc3RhbXASGAoHc2Vjb25kcxgBIAEoA1IHc2Vj"
    "b25kcxIUCgVuYW5vcxgCIAEoBVIFbmFub3NChQEKE2NvbS5nb29nbGUucHJvdG9idWZCDlRpbWVzdGFtcFByb3Rv"
    "UAFaMmdvb2dsZS5nb2xhbmcub3JnL3Byb3RvYnVmL3R5cGVzL2tub3duL3RpbWVzdGFtcHBi+AEBogIDR1BCqgIe"
    "R29vZ2xlLlByb3RvYnVmLldlbGxLbm93blR5cGVzYgZwcm90bzMK1QEKG2ZveGdsb3ZlL1Bvc2VzSW5GcmFtZS5w"
    "cm90bxIIZm94Z2xvdmUaE2ZveGdsb3ZlL1Bvc2UucHJvdG8aH2dvb2dsZS9wcm90b2J1Zi90aW1lc3RhbXAucHJv"
    "dG8ibgoMUG9zZXNJbkZyYW1lEi0KCXRpbWVzdGFtcBgBIAEoCzIaLmdvb2dsZS5wcm90b2J1Zi5UaW1lc3RhbXAS"
    "EAoIZnJhbWVfaWQYAiABKAkSHQoFcG9zZXMYAyADKAsyDi5mb3hnbG92ZS5Qb3NlYgZwcm90bzM="
)
_SCENE_UPDATE = (
    "Cl0KFGZveGdsb3ZlL0NvbG9yLnByb3RvEghmb3hnbG92ZSIzCgVDb2xvchIJCgFyGAEgASgBEgkKAWcYAiABKAES"
    "CQoBYhgDIAEoARIJCgFhGAQgASgBYgZwcm90bzMKZwoZZm94Z2xvdmUvUXVhdGVybmlvbi5wcm90bxIIZm94Z2xv"
    "dmUiOAoKUXVhdGVybmlvbhIJCgF4GAEgASgBEgkKAXkYAiABKAESCQoBehgDIAEoARIJCgF3GAQgASgBYgZwcm90"
    "bzMKVgoWZm94Z2xvdmUvVmVjdG9yMy5wcm90bxIIZm94Z2xvdmUiKgoHVmVjdG9yMxIJCgF4GAEgASgBEgkKAXkY"
    "AiABKAESCQoBehgDIAEoAWIGcHJvdG8zCrIBChNmb3hnbG92ZS9Qb3NlLnByb3RvEghmb3hnbG92ZRoZZm94Z2xv"
    "dmUvUXVhdGVybmlvbi5wcm90bxoWZm94Z2xvdmUvVmVjdG9yMy5wcm90byJWCgRQb3NlEiMKCHBvc2l0aW9uGAEg"
    "ASgLMhEuZm94Z2xvdmUuVmVjdG9yMxIpCgtvcmllbnRhdGlvbhgCIAEoCzIULmZveGdsb3ZlLlF1YXRlcm5pb25i"
    "BnByb3RvMwqHAgodZm94Z2xvdmUvQXJyb3dQcmltaXRpdmUucHJvdG8SCGZveGdsb3ZlGhRmb3hnbG92ZS9Db2xv"
    "ci5wcm90bxoTZm94Z2xvdmUvUG9zZS5wcm90byKoAQoOQXJyb3dQcmltaXRpdmUSHAoEcG9zZRgBIAEoCzIOLmZv"
    "eGdsb3ZlLlBvc2USFAoMc2hhZnRfbGVuZ3RoGAIgASgBEhYKDnNoYWZ0X2RpYW1ldGVyGAMgASgBEhMKC2hlYWRf"
    "bGVuZ3RoGAQgASgBEhUKDWhlYWRfZGlhbWV0ZXIYBSABKAESHgoFY29sb3IYBiABKAsyDy5mb3hnbG92ZS5Db2xv"
    "cmIGcHJvdG8zCuMBChxmb3hnbG92ZS9DdWJlUHJpbWl0aXZlLnByb3RvEghmb3hnbG92ZRoUZm94Z2xvdmUvQ29s"
    "b3IucHJvdG8aE2ZveGdsb3ZlL1Bvc2UucHJvdG8aFmZveGdsb3ZlL1ZlY3RvcjMucHJvdG8ibgoNQ3ViZVByaW1p"
    "dGl2ZRIcCgRwb3NlGAEgASgLMg4uZm94Z2xvdmUuUG9zZRIfCgRzaXplGAIgASgLMhEuZm94Z2xvdmUuVmVjdG9y"
    "MxIeCgVjb2xvchgDIAEoCzIPLmZveGdsb3ZlLkNvbG9yYgZwcm90bzMKlQIKIGZveGdsb3ZlL0N5bGluZGVyUHJp"
    "bWl0aXZlLnByb3RvEghmb3hnbG92ZRoUZm94Z2xvdmUvQ29sb3IucHJvdG8aE2ZveGdsb3ZlL1Bvc2UucHJvdG8a"
    "FmZveGdsb3ZlL1ZlY3RvcjMucHJvdG8imwEKEUN5bGluZGVyUHJpbWl0aXZlEhwKBHBvc2UYASABKAsyDi5mb3hn"
    "bG92ZS5Qb3NlEh8KBHNpemUYAiABKAsyES5mb3hnbG92ZS5WZWN0b3IzEhQKDGJvdHRvbV9zY2FsZRgDIAEoARIR"
    "Cgl0b3Bfc2NhbGUYBCABKAESHgoFY29sb3IYBSABKAsyDy5mb3hnbG92ZS5Db2xvcmIGcHJvdG8zClsKG2ZveGds"
    "b3ZlL0tleVZhbHVlUGFpci5wcm90bxIIZm94Z2xvdmUiKgoMS2V5VmFsdWVQYWlyEgsKA2tleRgBIAEoCRINCgV2"
    "YWx1ZRgCIAEoCWIGcHJvdG8zClQKFWZveGdsb3ZlL1BvaW50My5wcm90bxIIZm94Z2xvdmUiKQoGUG9pbnQzEgkK"
    "AXgYASABKAESCQoBeRgCIAEoARIJCgF6GAMgASgBYgZwcm90bzMKpAMKHGZveGdsb3ZlL0xpbmVQcmltaXRpdmUu"
    "cHJvdG8SCGZveGdsb3ZlGhRmb3hnbG92ZS9Db2xvci5wcm90bxoVZm94Z2xvdmUvUG9pbnQzLnByb3RvGhNmb3hn"
    "bG92ZS9Qb3NlLnByb3RvIq8CCg1MaW5lUHJpbWl0aXZlEioKBHR5cGUYASABKA4yHC5mb3hnbG92ZS5MaW5lUHJp"
    "bWl0aXZlLlR5cGUSHAoEcG9zZRgCIAEoCzIOLmZveGdsb3ZlLlBvc2USEQoJdGhpY2tuZXNzGAMgASgBEhcKD3Nj"
    "YWxlX2ludmFyaWFudBgEIAEoCBIgCgZwb2ludHMYBSADKAsyEC5mb3hnbG92ZS5Qb2ludDMSHgoFY29sb3IYBiAB"
    "KAsyDy5mb3hnbG92ZS5Db2xvchIfCgZjb2xvcnMYByADKAsyDy5mb3hnbG92ZS5Db2xvchIPCgdpbmRpY2VzGAgg"
    "AygHIjQKBFR5cGUSDgoKTElORV9TVFJJUBAAEg0KCUxJTkVfTE9PUBABEg0KCUxJTkVfTElTVBACYgZwcm90bzMK"
    "rgIKHWZveGdsb3ZlL01vZGVsUHJpbWl0aXZlLnByb3RvEghmb3hnbG92ZRoUZm94Z2xvdmUvQ29sb3IucHJvdG8a"
    "E2ZveGdsb3ZlL1Bvc2UucHJvdG8aFmZveGdsb3ZlL1ZlY3RvcjMucHJvdG8itwEKDk1vZGVsUHJpbWl0aXZlEhwK"
    "BHBvc2UYASABKAsyDi5mb3hnbG92ZS5Qb3NlEiAKBXNjYWxlGAIgASgLMhEuZm94Z2xvdmUuVmVjdG9yMxIeCgVj"
    "b2xvchgDIAEoCzIPLmZveGdsb3ZlLkNvbG9yEhYKDm92ZXJyaWRlX2NvbG9yGAQgASgIEgsKA3VybBgFIAEoCRIS"
    "CgptZWRpYV90eXBlGAYgASgJEgwKBGRhdGEYByABKAxiBnByb3RvMwrnAQoeZm94Z2xvdmUvU3BoZXJlUHJpbWl0"
    "aXZlLnByb3RvEghmb3hnbG92ZRoUZm94Z2xvdmUvQ29sb3IucHJvdG8aE2ZveGdsb3ZlL1Bvc2UucHJvdG8aFmZv"
    "eGdsb3ZlL1ZlY3RvcjMucHJvdG8icAoPU3BoZXJlUHJpbWl0aXZlEhwKBHBvc2UYASABKAsyDi5mb3hnbG92ZS5Q"
    "b3NlEh8KBHNpemUYAiABKAsyES5mb3hnbG92ZS5WZWN0b3IzEh4KBWNvbG9yGAMgASgLMg8uZm94Z2xvdmUuQ29s"
    "b3JiBnByb3RvMwr4AQocZm94Z2xvdmUvVGV4dFByaW1pdGl2ZS5wcm90bxIIZm94Z2xvdmUaFGZveGdsb3ZlL0Nv"
    "bG9yLnByb3RvGhNmb3hnbG92ZS9Qb3NlLnByb3RvIpoBCg1UZXh0UHJpbWl0aXZlEhwKBHBvc2UYASABKAsyDi5m"
    "b3hnbG92ZS5Qb3NlEhEKCWJpbGxib2FyZBgCIAEoCBIRCglmb250X3NpemUYAyABKAESFwoPc2NhbGVfaW52YXJp"
    "YW50GAQgASgIEh4KBWNvbG9yGAUgASgLMg8uZm94Z2xvdmUuQ29sb3ISDAoEdGV4dBgGIAEoCWIGcHJvdG8zCqYC"
    "CiRmb3hnbG92ZS9UcmlhbmdsZUxpc3RQcmltaXRpdmUucHJvdG8SCGZveGdsb3ZlGhRmb3hnbG92ZS9Db2xvci5w"
    "cm90bxoVZm94Z2xvdmUvUG9pbnQzLnByb3RvGhNmb3hnbG92ZS9Qb3NlLnByb3RvIqkBChVUcmlhbmdsZUxpc3RQ"
    "cmltaXRpdmUSHAoEcG9zZRgBIAEoCzIOLmZveGdsb3ZlLlBvc2USIAoGcG9pbnRzGAIgAygLMhAuZm94Z2xvdmUu"
    "UG9pbnQzEh4KBWNvbG9yGAMgASgLMg8uZm94Z2xvdmUuQ29sb3ISHwoGY29sb3JzGAQgAygLMg8uZm94Z2xvdmUu"
    "Q29sb3ISDwoHaW5kaWNlcxgFIAMoB2IGcHJvdG8zCvsBCh5nb29nbGUvcHJvdG9idWYvZHVyYXRpb24ucHJvdG8S"
    "D2dvb2dsZS5wcm90b2J1ZiI6CghEdXJhdGlvbhIYCgdzZWNvbmRzGAEgASgDUgdzZWNvbmRzEhQKBW5hbm9zGAIg"
    "ASgFUgVuYW5vc0KDAQoTY29tLmdvb2dsZS5wcm90b2J1ZkINRHVyYXRpb25Qcm90b1ABWjFnb29nbGUuZ29sYW5n"
    "Lm9yZy9wcm90b2J1Zi90eXBlcy9rbm93bi9kdXJhdGlvbnBi+AEBogIDR1BCqgIeR29vZ2xlLlByb3RvYnVmLldl"
    "bGxLbm93blR5cGVzYgZwcm90bzMK/wEKH2dvb2dsZS9wcm90b2J1Zi90aW1lc3RhbXAucHJvdG8SD2dvb2dsZS5w"
    "cm90b2J1ZiI7CglUaW1lc3RhbXASGAoHc2Vjb25kcxgBIAEoA1IHc2Vjb25kcxIUCgVuYW5vcxgCIAEoBVIFbmFu"
    "b3NChQEKE2NvbS5nb29nbGUucHJvdG9idWZCDlRpbWVzdGFtcFByb3RvUAFaMmdvb2dsZS5nb2xhbmcub3JnL3By"
    "b3RvYnVmL3R5cGVzL2tub3duL3RpbWVzdGFtcHBi+AEBogIDR1BCqgIeR29vZ2xlLlByb3RvYnVmLldlbGxLbm93"
    "blR5cGVzYgZwcm90bzMKsgcKGmZveGdsb3ZlL1NjZW5lRW50aXR5LnByb3RvEghmb3hnbG92ZRodZm94Z2xvdmUv"
    "QXJyb3dQcmltaXRpdmUucHJvdG8aHGZveGdsb3ZlL0N1YmVQcmltaXRpdmUucHJvdG8aIGZveGdsb3ZlL0N5bGlu"
    "ZGVyUHJpbWl0aXZlLnByb3RvGhtmb3hnbG92ZS9LZXlWYWx1ZVBhaXIucHJvdG8aHGZveGdsb3ZlL0xpbmVQcmlt"
    "aXRpdmUucHJvdG8aHWZveGdsb3ZlL01vZGVsUHJpbWl0aXZlLnByb3RvGh5mb3hnbG92ZS9TcGhlcmVQcmltaXRp"
    "dmUucHJvdG8aHGZveGdsb3ZlL1RleHRQcmltaXRpdmUucHJvdG8aJGZveGdsb3ZlL1RyaWFuZ2xlTGlzdFByaW1p"
    "dGl2ZS5wcm90bxoeZ29vZ2xlL3Byb3RvYnVmL2R1cmF0aW9uLnByb3RvGh9nb29nbGUvcHJvdG9idWYvdGltZXN0"
    "YW1wLnByb3RvIqMECgtTY2VuZUVudGl0eRItCgl0aW1lc3RhbXAYASABKAsyGi5nb29nbGUucHJvdG9idWYuVGlt"
    "ZXN0YW1wEhAKCGZyYW1lX2lkGAIgASgJEgoKAmlkGAMgASgJEisKCGxpZmV0aW1lGAQgASgLMhkuZ29vZ2xlLnBy"
    "b3RvYnVmLkR1cmF0aW9uEhQKDGZyYW1lX2xvY2tlZBgFIAEoCBIoCghtZXRhZGF0YRgGIAMoCzIWLmZveGdsb3Zl"
    "LktleVZhbHVlUGFpchIoCgZhcnJvd3MYByADKAsyGC5mb3hnbG92ZS5BcnJvd1ByaW1pdGl2ZRImCgVjdWJlcxgI"
    "IAMoCzIXLmZveGdsb3ZlLkN1YmVQcmltaXRpdmUSKgoHc3BoZXJlcxgJIAMoCzIZLmZveGdsb3ZlLlNwaGVyZVBy"
    "aW1pdGl2ZRIuCgljeWxpbmRlcnMYCiADKAsyGy5mb3hnbG92ZS5DeWxpbmRlclByaW1pdGl2ZRImCgVsaW5lcxgL"
    "IAMoCzIXLmZveGdsb3ZlLkxpbmVQcmltaXRpdmUSMgoJdHJpYW5nbGVzGAwgAygLMh8uZm94Z2xvdmUuVHJpYW5n"
    "bGVMaXN0UHJpbWl0aXZlEiYKBXRleHRzGA0gAygLMhcuZm94Z2xvdmUuVGV4dFByaW1pdGl2ZRIoCgZtb2RlbHMY"
    "DiADKAsyGC5mb3hnbG92ZS5Nb2RlbFByaW1pdGl2ZWIGcHJvdG8zCv4BCiJmb3hnbG92ZS9TY2VuZUVudGl0eURl"
    "bGV0aW9uLnByb3RvEghmb3hnbG92ZRofZ29vZ2xlL3Byb3RvYnVmL3RpbWVzdGFtcC5wcm90byKkAQoTU2NlbmVF"
    "bnRpdHlEZWxldGlvbhItCgl0aW1lc3RhbXAYASABKAsyGi5nb29nbGUucHJvdG9idWYuVGltZXN0YW1wEjAKBHR5"
    "cGUYAiABKA4yIi5mb3hnbG92ZS5TY2VuZUVudGl0eURlbGV0aW9uLlR5cGUSCgoCaWQYAyABKAkiIAoEVHlwZRIP"
    "CgtNQVRDSElOR19JRBAAEgcKA0FMTBABYgZwcm90bzMK2AEKGmZveGdsb3ZlL1NjZW5lVXBkYXRlLnByb3RvEghm"
    "b3hnbG92ZRoaZm94Z2xvdmUvU2NlbmVFbnRpdHkucHJvdG8aImZveGdsb3ZlL1NjZW5lRW50aXR5RGVsZXRpb24u"
    "cHJvdG8iaAoLU2NlbmVVcGRhdGUSMAoJZGVsZXRpb25zGAEgAygLMh0uZm94Z2xvdmUuU2NlbmVFbnRpdHlEZWxl"
    "dGlvbhInCghlbnRpdGllcxgCIAMoCzIVLmZveGdsb3ZlLlNjZW5lRW50aXR5YgZwcm90bzM="
)

POSES_IN_FRAME = base64.b64decode("".join(_POSES_IN_FRAME))
SCENE_UPDATE = base64.b64decode("".join(_SCENE_UPDATE))
