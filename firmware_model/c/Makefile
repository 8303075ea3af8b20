# The C firmware core: host checks and Cortex-M4F size figures.
#   make size    cross-compile the core for a Cortex-M4F (arm-none-eabi-gcc) and print
#                arm-none-eabi-size of the core, the packing code and one board's state
#   make host    the standalone SocketCAN board program (host/thmas_board_socketcan)
WARN = -std=c99 -Wall -Wextra -Wconversion -Wshadow -Werror -ffp-contract=off
ARM = arm-none-eabi-gcc -mcpu=cortex-m4 -mfpu=fpv4-sp-d16 -mfloat-abi=hard -mthumb -Os \
      -ffreestanding -ffunction-sections -fdata-sections
BUILD = build/arm
CORE = $(BUILD)/thmas_board.o $(BUILD)/thmas.o $(BUILD)/board.o

.PHONY: size host
size: $(CORE) $(BUILD)/core.elf
	arm-none-eabi-size $(CORE) $(BUILD)/core.elf

$(BUILD)/%.o: %.c thmas_board.h thmas.h thmas_topology.h | $(BUILD)
	$(ARM) $(WARN) -I. -c $< -o $@

$(BUILD)/board.o: arm/board.c thmas_board.h | $(BUILD)
	$(ARM) $(WARN) -I. -c $< -o $@

$(BUILD):
	mkdir -p $@

host: build/thmas_board_socketcan

build/thmas_board_socketcan: host/thmas_board_socketcan.c thmas_board.c thmas.c thmas_board.h thmas.h thmas_topology.h
	mkdir -p build
	$(CC) $(WARN) -D_DEFAULT_SOURCE -O2 -I. host/thmas_board_socketcan.c thmas_board.c thmas.c -o $@ -lm

# linked (unused code dropped, libgcc's soft double and newlib's memset in): what a board flashes
$(BUILD)/core.elf: $(CORE)
	$(ARM) -nostartfiles -Wl,--gc-sections -Wl,--entry=board_start -Wl,-u,board_rx -Wl,-u,board_tick -Wl,-Map=$(BUILD)/core.map \
	  --specs=nano.specs --specs=nosys.specs $(CORE) -lm -o $@
