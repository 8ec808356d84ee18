"""Wire codecs, sans-I/O: VSTM v1 messages, serial COBS+CRC-32 framing, CAN frames, ``.vstm`` recordings.

Nothing here does I/O or imports asyncio (except the small synchronous file helpers of
``recording``); sources feed bytes in and take decoded records out.
"""
