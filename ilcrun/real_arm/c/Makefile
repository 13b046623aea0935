# Makefile of the C controller written by `ilcrun codegen` (see ilc_controller.h).
#   make            libilc_controller.a, libilc_controller.so and the program replay
#   make clean      removes what make built
# The system C compiler (cc) with -O2; override with e.g. `make CC=gcc CFLAGS="-O2 -march=native"`.
CC ?= cc
CFLAGS ?= -O2
AR ?= ar

OBJS = ilc_casadi.o ilc_table.o ilc_controller.o

all: libilc_controller.a libilc_controller.so replay

%.o: %.c ilc_controller.h ilc_config.h ilc_casadi.h
	$(CC) $(CFLAGS) -fPIC -c $< -o $@

libilc_controller.a: $(OBJS)
	$(AR) rcs $@ $(OBJS)

libilc_controller.so: $(OBJS)
	$(CC) $(CFLAGS) -shared -o $@ $(OBJS) -lm

replay: replay.o libilc_controller.a
	$(CC) $(CFLAGS) -o $@ replay.o libilc_controller.a -lm

clean:
	rm -f $(OBJS) replay.o libilc_controller.a libilc_controller.so replay

.PHONY: all clean
