# The C firmware core: host checks and Cortex-M4F size figures.
#   make size    cross-compile the core for a Cortex-M4F (arm-none-eabi-gcc) and print
#                arm-none-eabi-size of the core, the packing code and one board's state
#   make host    the standalone SocketCAN board program (host/thmas_board_socketcan)
#   make fuzz    libFuzzer's target for the receive path (host/fuzz.c), ASan + UBSan
#   make target  the frame-script runner (arm/script.c) for the host and, linked from the
#                objects of `make size`, for a Cortex-M4F under qemu-system-arm (mps2-an386)
WARN = -std=c99 -Wall -Wextra -Wconversion -Wshadow -Werror -ffp-contract=off
ARM = arm-none-eabi-gcc -mcpu=cortex-m4 -mfpu=fpv4-sp-d16 -mfloat-abi=hard -mthumb -Os \
      -ffreestanding -ffunction-sections -fdata-sections
BUILD = build/arm
CORE = $(BUILD)/thmas_board.o $(BUILD)/thmas.o $(BUILD)/board.o

.PHONY: size host target fuzz
size: $(CORE) $(BUILD)/core.elf
	arm-none-eabi-size $(CORE) $(BUILD)/core.elf

$(BUILD)/%.o: %.c thmas_board.h thmas.h thmas_topology.h thmas_formats.h | $(BUILD)
	$(ARM) $(WARN) -I. -c $< -o $@

$(BUILD)/board.o: arm/board.c thmas_board.h | $(BUILD)
	$(ARM) $(WARN) -I. -c $< -o $@

$(BUILD):
	mkdir -p $@

host: build/thmas_board_socketcan

build/thmas_board_socketcan: host/thmas_board_socketcan.c thmas_board.c thmas.c thmas_board.h thmas.h thmas_topology.h thmas_formats.h thmas_plant.h
	mkdir -p build
	$(CC) $(WARN) -D_DEFAULT_SOURCE -O2 -I. host/thmas_board_socketcan.c thmas_board.c thmas.c -o $@ -lm

# libFuzzer's target for the receive path, under ASan + UBSan (clang: CLANG=clang-14 where
# the plain name is missing)
CLANG ?= $(shell command -v clang-14 || command -v clang)
fuzz: build/fuzz

build/fuzz: host/fuzz.c thmas_board.c thmas.c thmas_board.h thmas.h thmas_topology.h thmas_formats.h
	mkdir -p build
	$(CLANG) $(WARN) -g -O1 -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all \
	  -I. host/fuzz.c thmas_board.c thmas.c -o $@ -lm

target: build/script $(BUILD)/script.elf

build/script: arm/script.c thmas_board.c thmas.c thmas_board.h thmas.h thmas_topology.h thmas_formats.h thmas_plant.h
	mkdir -p build
	$(CC) $(WARN) -O2 -I. arm/script.c thmas_board.c thmas.c -o $@ -lm

# the core's objects as `make size` builds them, with newlib and semihosting (rdimon)
$(BUILD)/script.elf: $(BUILD)/thmas_board.o $(BUILD)/thmas.o arm/script.c arm/vectors.c thmas_board.h thmas_plant.h | $(BUILD)
	$(ARM) $(WARN) -I. -c arm/script.c -o $(BUILD)/script.o
	$(ARM) $(WARN) -c arm/vectors.c -o $(BUILD)/vectors.o
	$(ARM) --specs=rdimon.specs -Wl,--section-start=.vectors=0x0 $(BUILD)/vectors.o \
	  $(BUILD)/script.o $(BUILD)/thmas_board.o $(BUILD)/thmas.o -lm -o $@

# linked (unused code dropped, libgcc's soft double and newlib's memset in): what a board flashes
$(BUILD)/core.elf: $(CORE)
	$(ARM) -nostartfiles -Wl,--gc-sections -Wl,--entry=board_start -Wl,-u,board_rx -Wl,-u,board_tick -Wl,-Map=$(BUILD)/core.map \
	  --specs=nano.specs --specs=nosys.specs $(CORE) -lm -o $@
