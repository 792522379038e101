"""How long the 264557f Droplet firmware takes, derived from its own constants in one place.

cu-droplet commit 264557f, ``DropletHardware/``:

- the RTC runs from the 1.024 kHz internal oscillator (droplet_init.c
  ``CLK_RTCSRC_RCOSC_gc``), and ``delay_ms(n)`` waits n RTC ticks, so every
  "ms" of the firmware is a tick of 1/1024 s; ``schedule_task(5, ...)`` runs the
  task 5 ticks after the command (serial_handler.c ``handle_rnb_collect``);
- ``collect_rnb_data`` waits ``delay_ms(100)``, takes the baseline (36
  ``get_IR_sensor`` calls), then per try broadcasts ``"rnb_t " + power`` (7 data
  bytes + 3 header bytes, each Golay-encoded into 3 bytes, 8N1 at 2400 baud:
  IRcom.c ``ir_com_init``) and waits for channel 5 to finish sending, then
  ``get_IR_range_readings`` (Range_Algorithms.h: POST_BROADCAST_DELAY 15,
  TIME_FOR_SET_IR_POWERS 2, per emitter 7 readings of max(2 ticks, six sensor
  reads) + 5 ticks, then DELAY_BETWEEN_RB_TRANSMISSIONS 35); retries wait
  ``delay_ms(1000)``; 5 tries;
- ``get_IR_sensor`` (IR_sensor.c) is 3 conversions of the 8-bit ADC with
  prescaler DIV512 at 32 MHz: about 0.33 ms each (5 ADC clocks a conversion plus
  the code around it), so the baseline is about 12 ms;
- ``OK_to_send`` polls a stuck receiver 21 times with ``_delay_ms(10)`` (real ms).

- the console prints at 115200 baud 8N1, blocking (``pc_com_putchar``): a
  character is on the wire 10/115200 s after the one before.

Not in the source (so not modelled): the float arithmetic of the estimate (a few ms).
"""

from __future__ import annotations

RTC_HZ = 1024.0                 # RTC ticks a second; every firmware "ms" is one tick
SCHEDULE_TICKS = 5              # handle_rnb_collect: schedule_task(5, collect_rnb_data, power)
COLLECT_DELAY_TICKS = 100       # collect_rnb_data: delay_ms(100) before the baseline
RETRY_DELAY_TICKS = 1000        # delay_ms(1000) before each retry
MAX_TRIES = 5
COMMAND_GAP_TICKS = 5           # handle_serial_command ignores a command < 5 ticks after the last

# Range_Algorithms.h
NUMBER_OF_RB_MEASUREMENTS = 8
POST_BROADCAST_DELAY = 15
TIME_FOR_SET_IR_POWERS = 2
TIME_FOR_GET_IR_VALS = 2
DELAY_BETWEEN_RB_MEASUREMENTS = 5
DELAY_BETWEEN_RB_TRANSMISSIONS = 35

# IR link (IRcom.c / IRcom.h)
IR_BAUD = 2400.0
IR_BITS_PER_BYTE = 10           # 8N1: start + 8 data + stop
GOLAY_BYTES_PER_BYTE = 3        # golay_encode: 12 bits -> 24 bits, sent as 3 UART bytes
HEADER_LEN = 3
RNB_REQUEST_BYTES = 7           # "rnb_t " plus the power byte (cmd[6] = power)

# ADC (IR_sensor.c): one get_IR_sensor call, measured-order estimate from the prescaler
ADC_READ_S = 0.333e-3
SENSORS = 6

# The console (pc_com.c): 115200 baud 8N1, printf blocks on the UART (pc_com_putchar)
CONSOLE_BAUD = 115200.0
CONSOLE_BYTE_S = 10 / CONSOLE_BAUD

# OK_to_send: a busy receiver is polled every _delay_ms(10) (CPU ms) and reset after 20
RX_BUSY_POLL_S = 0.010
RX_BUSY_POLLS = 21


def ticks(n: float) -> float:
    """Seconds of n RTC ticks."""
    return n / RTC_HZ


def packet_s(data_bytes: int = RNB_REQUEST_BYTES) -> float:
    """Seconds to send one IR packet of `data_bytes` (+ header), Golay-coded at 2400 baud."""
    return (data_bytes + HEADER_LEN) * GOLAY_BYTES_PER_BYTE * IR_BITS_PER_BYTE / IR_BAUD


def baseline_s(n: int = SENSORS) -> float:
    """get_baseline_readings: n x n sensor reads (about 12 ms for n = 6)."""
    return n * n * ADC_READ_S


def reading_s(n: int = SENSORS) -> float:
    """One reading of all n sensors in get_IR_range_readings: at least TIME_FOR_GET_IR_VALS ticks."""
    return max(ticks(TIME_FOR_GET_IR_VALS), n * ADC_READ_S)


def readings_s(n: int = SENSORS) -> float:
    """get_IR_range_readings: the delays, then 7 readings + 5 ticks per emitter, 35 ticks after each."""
    per_emitter = ((NUMBER_OF_RB_MEASUREMENTS - 1) * (reading_s(n) + ticks(DELAY_BETWEEN_RB_MEASUREMENTS))
                   + ticks(DELAY_BETWEEN_RB_TRANSMISSIONS))
    return ticks(POST_BROADCAST_DELAY + TIME_FOR_SET_IR_POWERS) + n * per_emitter


def lead_s(n: int = SENSORS) -> float:
    """From the command's arrival to the first request: scheduling, delay_ms(100), baseline."""
    return ticks(SCHEDULE_TICKS + COLLECT_DELAY_TICKS) + baseline_s(n)


def try_s(n: int = SENSORS) -> float:
    """One try: the request packet, then the readings (about 0.646 s)."""
    return packet_s() + readings_s(n)


def console_s(nbytes: int) -> float:
    """Seconds the console takes to print `nbytes` characters."""
    return nbytes * CONSOLE_BYTE_S


def first_try_s(n: int = SENSORS) -> float:
    """Arrival of ``rnb_c`` to the start of its result when the first try is heard (0.75 s)."""
    return lead_s(n) + try_s(n)


def give_up_s(n: int = SENSORS) -> float:
    """Arrival of ``rnb_c`` to the start of ``Gave up``: 5 tries, 4 pauses of 1000 ticks (7.2 s)."""
    return lead_s(n) + MAX_TRIES * try_s(n) + (MAX_TRIES - 1) * ticks(RETRY_DELAY_TICKS)
