"""The PIL protocol's constants (README "PIL"): the target side is generated from them
(codegen.porting), the host side (verify.pil) speaks them. No imports: the command line's
parser reads the link's defaults without loading numpy."""

PIL_VERSION = 1
PIL_SOF = 0xA5
PIL_HELLO, PIL_RESET, PIL_STEP, PIL_SELFTEST = 0x01, 0x02, 0x03, 0x04
PIL_REPLY = 0x80                 # reply type = request type | PIL_REPLY
PIL_NAK = 0x7F
PIL_NAK_CODES = {1: "CRC mismatch", 2: "bad length", 3: "unknown message type", 4: "bad controller index"}
PIL_MAX_IN = 33                  # largest host -> target payload (STEP: index + 8 x 4 bytes)
PIL_TARGET_NAME_LEN = 16
# the link's defaults (the F28335 example's main.c opens SCI-A at PIL_BAUD)
PIL_BAUD = 115200
PIL_TIMEOUT_S = 2.0              # seconds the host waits for each reply
