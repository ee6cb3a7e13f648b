# The standalone build of the C library, its CLI and its tests (no Python needed).
#
#   make -C csrc                         build/libpydnet.a, build/libpydnet.so, build/include/pydnet.h,
#                                        build/pydnet (the CLI)
#   make -C csrc tests                   build the test programs (build/tests/)
#   make -C csrc test                    build and run the C tests (under qemu when cross-compiling)
#   make -C csrc CC=aarch64-linux-gnu-gcc BUILD=build/aarch64 test
#                                        cross-compile for AArch64 (NEON kernels) and test under qemu
#   make -C csrc SANITIZE=address,undefined BUILD=build/asan test
#                                        the tests under AddressSanitizer + UBSan (gcc or clang)
#   make -C csrc fuzz-run FUZZ_SECONDS=60
#                                        libFuzzer on pydnet_load_from_memory (clang; ASan + UBSan)
#   make -C csrc fuzz-run-ppm FUZZ_SECONDS=60 (or FUZZ_RUNS=1000000)
#                                        libFuzzer on the CLI's PPM reader
#   make -C csrc fuzz-run-plan FUZZ_SECONDS=30
#                                        libFuzzer on pydnet_options.plan
#   make -C csrc BUILD=build/valgrind valgrind
#                                        the C and CLI tests under valgrind's memcheck
#   make -C csrc examples                csrc/examples/ linked against the static library
#   make -C csrc install PREFIX=/usr/local [DESTDIR=...]
#   make -C csrc clean
#
# Variables: CC, AR, BUILD (output folder, default build),
# WERROR=1 (warnings are errors), SANITIZE=list (-fsanitize=list), CFLAGS / LDFLAGS (appended),
# RUN (how to run target binaries; defaults to qemu-ARCH -L /usr/TRIPLET for a foreign target),
# FUZZ_CC (clang), FUZZ_SECONDS, FUZZ_RUNS, PREFIX, DESTDIR.
#
# The library's sources and per-file ISA flags come from sources.mk, which the Python build reads
# too: a source added there is built here with no change to this file.

include sources.mk

BUILD ?= build
WERROR ?= 0
SANITIZE ?=
PREFIX ?= /usr/local
FUZZ_CC ?= clang
FUZZ_SECONDS ?= 60
FUZZ_MAX_LEN ?= 65536

# The target, from the compiler itself, so that CC=aarch64-linux-gnu-gcc needs nothing else.
TRIPLET := $(shell $(CC) -dumpmachine)
ifeq ($(TRIPLET),)
$(error cannot run '$(CC) -dumpmachine': is CC=$(CC) installed?)
endif
ARCH := $(firstword $(subst -, ,$(TRIPLET)))
HOST_ARCH := $(shell uname -m)

ifeq ($(ARCH),x86_64)
ISA_SOURCES := $(PYDNET_SOURCES_X86_64)
else ifeq ($(ARCH),aarch64)
ISA_SOURCES := $(PYDNET_SOURCES_AARCH64)
else
ISA_SOURCES :=
endif
LIB_SOURCES := $(PYDNET_SOURCES) $(ISA_SOURCES)

# A cross compiler's archiver (aarch64-linux-gnu-ar) when there is one.
ifeq ($(origin AR),default)
ifneq ($(ARCH),$(HOST_ARCH))
AR := $(or $(shell command -v $(TRIPLET)-ar 2>/dev/null),ar)
endif
endif

# Run target binaries natively, or under qemu-user for another architecture.
ifneq ($(ARCH),$(HOST_ARCH))
RUN ?= qemu-$(ARCH) -L /usr/$(TRIPLET)
else
RUN ?=
endif

WARN_FLAGS := -Wall -Wextra
ifeq ($(WERROR),1)
WARN_FLAGS += -Werror
endif
ifneq ($(SANITIZE),)
SAN_FLAGS := -fsanitize=$(SANITIZE) -fno-sanitize-recover=all -fno-omit-frame-pointer -g
else
SAN_FLAGS :=
endif

# sources.mk's flags (-std=c11 -O3 -pthread -fvisibility=hidden).
BASE_CFLAGS := $(PYDNET_CFLAGS) $(WARN_FLAGS) $(SAN_FLAGS)
LIB_CFLAGS := $(BASE_CFLAGS) -fPIC -Iinclude -Ikernels
TOOL_CFLAGS := $(BASE_CFLAGS) -Iinclude -Ikernels -Itests
LINK_FLAGS := -pthread $(SAN_FLAGS) $(LDFLAGS)
LIBS := -lm

OBJ_DIR := $(BUILD)/obj
LIB_OBJECTS := $(addprefix $(OBJ_DIR)/,$(LIB_SOURCES:.c=.o))
STATIC_LIB := $(BUILD)/libpydnet.a
SHARED_LIB := $(BUILD)/libpydnet.so
HEADER := $(BUILD)/include/pydnet.h
CLI := $(BUILD)/pydnet

TEST_DIR := $(BUILD)/tests
TEST_COMMON := tests/check.c tests/weights_gen.c
TEST_BIN := $(TEST_DIR)/pydnet_tests
NOALLOC_BIN := $(TEST_DIR)/test_noalloc
MAKE_WEIGHTS := $(TEST_DIR)/make_weights
TEST_DATA := $(abspath tests)
# The test suite refuses pthread_create on demand (tests/test_threadpool.c).
THREAD_WRAP := -Wl,--wrap=pthread_create
# ... and shows pydnet_infer_frame_in_buffer a workspace size that overflows (tests/test_errors.c).
SIZE_WRAP := -Wl,--wrap=pydnet_workspace_size
NOALLOC_WRAP := -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=aligned_alloc,--wrap=posix_memalign,--wrap=free

EXAMPLES := $(patsubst examples/%.c,$(BUILD)/examples/%,$(wildcard examples/*.c))

# Every object depends on the configuration, so that changing CC or the flags in the same
# BUILD folder rebuilds everything instead of mixing objects.
CONFIG := $(CC) $(TRIPLET) $(LIB_CFLAGS) $(CFLAGS)
CONFIG_STAMP := $(BUILD)/config.stamp
$(shell mkdir -p $(BUILD) && echo '$(CONFIG)' | cmp -s - $(CONFIG_STAMP) || echo '$(CONFIG)' > $(CONFIG_STAMP))

.PHONY: all lib cli tests test test-c test-noalloc test-cli examples install uninstall clean \
        fuzz fuzz-corpus fuzz-run fuzz-run-ppm fuzz-run-plan valgrind sizes info
.DEFAULT_GOAL := all

all: lib cli

lib: $(STATIC_LIB) $(SHARED_LIB) $(HEADER)

cli: $(CLI)

info:
	@echo "CC=$(CC) target=$(TRIPLET) arch=$(ARCH) host=$(HOST_ARCH) RUN=$(RUN)"
	@echo "library sources: $(LIB_SOURCES)"
	@echo "ISA flags:$(foreach s,$(LIB_SOURCES),$(if $(PYDNET_FLAGS_$(basename $(notdir $(s)))), $(notdir $(s)): $(PYDNET_FLAGS_$(basename $(notdir $(s))));))"

$(OBJ_DIR)/%.o: %.c $(CONFIG_STAMP)
	@mkdir -p $(@D)
	$(CC) $(LIB_CFLAGS) $(PYDNET_FLAGS_$(notdir $*)) $(CFLAGS) -MMD -MP -c $< -o $@

$(STATIC_LIB): $(LIB_OBJECTS)
	@rm -f $@
	$(AR) rcs $@ $^

$(SHARED_LIB): $(LIB_OBJECTS)
	$(CC) -shared -Wl,-soname,$(SONAME) -o $@ $^ $(LINK_FLAGS) $(LIBS)
	ln -sf $(notdir $@) $(BUILD)/$(SONAME)

$(HEADER): include/pydnet.h include/pydnet_version.h
	@mkdir -p $(@D)
	cp $^ $(@D)/

$(CLI): cli/pydnet.c cli/netpbm.c cli/netpbm.h cli/median.h $(STATIC_LIB) include/pydnet.h \
        $(CONFIG_STAMP)
	$(CC) $(TOOL_CFLAGS) $(CFLAGS) -o $@ $(filter %.c,$^) $(STATIC_LIB) $(LINK_FLAGS) $(LIBS)

# ---------------------------------------------------------------- tests

TEST_HEADERS := tests/check.h tests/suites.h tests/weights_gen.h include/pydnet.h kernels/kernels.h \
                kernels/kernels.inc common/aligned_alloc.h common/crc32.h src/threadpool.h

tests: $(TEST_BIN) $(NOALLOC_BIN) $(MAKE_WEIGHTS)

$(TEST_BIN): tests/test_main.c tests/test_kernels.c tests/test_model.c tests/test_errors.c \
             tests/test_threadpool.c $(TEST_COMMON) $(TEST_HEADERS) $(STATIC_LIB)
	@mkdir -p $(@D)
	$(CC) $(TOOL_CFLAGS) -DPYDNET_TEST_DATA='"$(TEST_DATA)"' $(CFLAGS) -o $@ \
	  $(filter %.c,$^) $(STATIC_LIB) $(LINK_FLAGS) $(THREAD_WRAP) $(SIZE_WRAP) $(LIBS)

$(NOALLOC_BIN): tests/test_noalloc.c $(TEST_COMMON) $(TEST_HEADERS) $(STATIC_LIB)
	@mkdir -p $(@D)
	$(CC) $(TOOL_CFLAGS) -DPYDNET_TEST_DATA='"$(TEST_DATA)"' $(CFLAGS) -o $@ \
	  $(filter %.c,$^) $(STATIC_LIB) $(LINK_FLAGS) $(NOALLOC_WRAP) $(LIBS)

$(MAKE_WEIGHTS): tests/make_weights.c tests/weights_gen.c tests/weights_gen.h common/crc32.h \
                 $(CONFIG_STAMP)
	@mkdir -p $(@D)
	$(CC) $(TOOL_CFLAGS) $(CFLAGS) -o $@ $(filter %.c,$^) $(LINK_FLAGS) $(LIBS)

# The three run one after the other (their outputs stay apart), after everything is built.
test: tests $(CLI)
	@$(MAKE) --no-print-directory test-c
	@$(MAKE) --no-print-directory test-noalloc
	@$(MAKE) --no-print-directory test-cli

test-c: $(TEST_BIN)
	$(RUN) $(TEST_BIN) --data $(TEST_DATA)

# The allocation counter, then its control: measuring a path that allocates must fail.
test-noalloc: $(NOALLOC_BIN)
	$(RUN) $(NOALLOC_BIN)
	@if $(RUN) $(NOALLOC_BIN) --control-fail > $(TEST_DIR)/noalloc-control.log 2>&1; then \
	  echo "test_noalloc --control-fail passed: the allocation counter cannot fail"; exit 1; \
	else echo "test_noalloc --control-fail fails as it must (the counter sees allocations)"; fi

test-cli: $(CLI) $(MAKE_WEIGHTS)
	RUN='$(RUN)' sh tests/cli_test.sh $(CLI) $(MAKE_WEIGHTS) $(TEST_DIR)/cli

# ---------------------------------------------------------------- examples

examples: $(EXAMPLES)

$(BUILD)/examples/%: examples/%.c $(STATIC_LIB) include/pydnet.h $(CONFIG_STAMP)
	@mkdir -p $(@D)
	$(CC) $(TOOL_CFLAGS) $(CFLAGS) -o $@ $< $(STATIC_LIB) $(LINK_FLAGS) $(LIBS)

# ---------------------------------------------------------------- install

# The version is include/pydnet_version.h's. The soname carries its major number: a release that
# breaks the ABI raises it, and programs linked against the old one keep finding theirs.
VERSION := $(shell sed -n 's/^.define PYDNET_VERSION "\([^"]*\)".*/\1/p' include/pydnet_version.h)
SOVERSION := $(firstword $(subst ., ,$(VERSION)))
ifeq ($(SOVERSION),)
$(error include/pydnet_version.h has no PYDNET_VERSION "MAJOR.MINOR.PATCH" line)
endif
SONAME := libpydnet.so.$(SOVERSION)
# What a static link needs besides libpydnet.a (pkg-config's Libs.private, the CMake static
# target): the thread runtime's flag as the library was linked with it, and the libraries.
LIBS_PRIVATE := $(strip $(filter -fopenmp -pthread -l%,$(LINK_FLAGS) $(LIBS)))

INSTALL_LIB := $(DESTDIR)$(PREFIX)/lib
INSTALL_INCLUDE := $(DESTDIR)$(PREFIX)/include
INSTALL_BIN := $(DESTDIR)$(PREFIX)/bin
INSTALL_CMAKE := $(INSTALL_LIB)/cmake/pydnet
SUBSTITUTE := sed -e 's|@PREFIX@|$(PREFIX)|g' -e 's|@VERSION@|$(VERSION)|g' \
              -e 's|@SOVERSION@|$(SOVERSION)|g' -e 's|@SONAME@|$(SONAME)|g' \
              -e 's|@LIBS_PRIVATE@|$(LIBS_PRIVATE)|g'

install: lib cli
	install -d $(INSTALL_LIB)/pkgconfig $(INSTALL_CMAKE) $(INSTALL_INCLUDE) $(INSTALL_BIN)
	install -m 644 $(STATIC_LIB) $(INSTALL_LIB)/
	install -m 755 $(SHARED_LIB) $(INSTALL_LIB)/libpydnet.so.$(VERSION)
	ln -sf libpydnet.so.$(VERSION) $(INSTALL_LIB)/$(SONAME)
	ln -sf $(SONAME) $(INSTALL_LIB)/libpydnet.so
	install -m 644 include/pydnet.h include/pydnet_version.h $(INSTALL_INCLUDE)/
	install -m 755 $(CLI) $(INSTALL_BIN)/
	$(SUBSTITUTE) install/pydnet.pc.in > $(INSTALL_LIB)/pkgconfig/pydnet.pc
	$(SUBSTITUTE) install/pydnet-config.cmake.in > $(INSTALL_CMAKE)/pydnet-config.cmake
	$(SUBSTITUTE) install/pydnet-config-version.cmake.in > $(INSTALL_CMAKE)/pydnet-config-version.cmake

uninstall:
	rm -f $(INSTALL_LIB)/libpydnet.a $(INSTALL_LIB)/libpydnet.so $(INSTALL_LIB)/$(SONAME) \
	  $(INSTALL_LIB)/libpydnet.so.$(VERSION) $(INSTALL_LIB)/pkgconfig/pydnet.pc \
	  $(INSTALL_CMAKE)/pydnet-config.cmake $(INSTALL_CMAKE)/pydnet-config-version.cmake \
	  $(INSTALL_INCLUDE)/pydnet.h $(INSTALL_INCLUDE)/pydnet_version.h $(INSTALL_BIN)/pydnet
	rmdir $(INSTALL_CMAKE) 2>/dev/null || true

# ---------------------------------------------------------------- valgrind

# The C tests and the CLI tests under valgrind's memcheck (build without SANITIZE, e.g.
# BUILD=build/valgrind): any error or a definite or indirect leak fails. valgrind's CPU has no
# AVX-512, so the dispatch picks AVX2 or scalar kernels, as on such a machine.
VALGRIND ?= valgrind --error-exitcode=99 --leak-check=full \
            --errors-for-leak-kinds=definite,indirect --show-leak-kinds=definite,indirect \
            --track-origins=yes
valgrind: tests $(CLI)
	$(VALGRIND) $(TEST_BIN) --data $(TEST_DATA)
	RUN='$(VALGRIND)' sh tests/cli_test.sh $(CLI) $(MAKE_WEIGHTS) $(TEST_DIR)/cli-valgrind

sizes: $(STATIC_LIB) $(SHARED_LIB) $(CLI)
	@ls -l $(STATIC_LIB) $(SHARED_LIB) $(CLI) | awk '{print $$5, $$9}'

# ---------------------------------------------------------------- fuzzing (clang, native only)

FUZZ_DIR := $(BUILD)/fuzz
FUZZ_SAN := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g
FUZZ_CFLAGS := $(PYDNET_CFLAGS) $(WARN_FLAGS) $(FUZZ_SAN) \
               -Iinclude -Ikernels
FUZZ_OBJECTS := $(addprefix $(FUZZ_DIR)/obj/,$(LIB_SOURCES:.c=.o))

$(FUZZ_DIR)/obj/%.o: %.c
	@mkdir -p $(@D)
	$(FUZZ_CC) $(FUZZ_CFLAGS) -fsanitize=fuzzer-no-link $(PYDNET_FLAGS_$(notdir $*)) -MMD -MP \
	  -c $< -o $@

$(FUZZ_DIR)/fuzz_load: fuzz/fuzz_load.c fuzz/require.h $(FUZZ_OBJECTS) include/pydnet.h common/crc32.h
	$(FUZZ_CC) $(FUZZ_CFLAGS) -fsanitize=fuzzer -Iinclude -o $@ $< $(FUZZ_OBJECTS) -pthread -lm

$(FUZZ_DIR)/make_corpus: fuzz/make_corpus.c tests/weights_gen.c tests/weights_gen.h common/crc32.h
	@mkdir -p $(@D)
	$(FUZZ_CC) -std=c11 -O2 $(WARN_FLAGS) -Itests -o $@ $(filter %.c,$^) -lm

$(FUZZ_DIR)/fuzz_ppm: fuzz/fuzz_ppm.c fuzz/require.h cli/netpbm.c cli/netpbm.h
	@mkdir -p $(@D)
	$(FUZZ_CC) $(FUZZ_CFLAGS) -fsanitize=fuzzer -o $@ $(filter %.c,$^) -lm

$(FUZZ_DIR)/fuzz_plan: fuzz/fuzz_plan.c fuzz/require.h tests/weights_gen.c tests/weights_gen.h \
                       $(FUZZ_OBJECTS) include/pydnet.h common/crc32.h
	$(FUZZ_CC) $(FUZZ_CFLAGS) -fsanitize=fuzzer -Iinclude -Itests -o $@ fuzz/fuzz_plan.c \
	  tests/weights_gen.c $(FUZZ_OBJECTS) -pthread -lm

fuzz: $(FUZZ_DIR)/fuzz_load $(FUZZ_DIR)/make_corpus $(FUZZ_DIR)/fuzz_ppm $(FUZZ_DIR)/fuzz_plan

fuzz-corpus: $(FUZZ_DIR)/make_corpus
	@rm -rf $(FUZZ_DIR)/seeds && mkdir -p $(FUZZ_DIR)/seeds $(FUZZ_DIR)/corpus
	$(FUZZ_DIR)/make_corpus $(FUZZ_DIR)/seeds

# libFuzzer exits non-zero on a crash, a sanitizer report, a leak or a timeout; the reproducer is
# written to $(FUZZ_DIR)/crash-*.
fuzz-run: fuzz fuzz-corpus
	$(FUZZ_DIR)/fuzz_load -max_total_time=$(FUZZ_SECONDS) -max_len=$(FUZZ_MAX_LEN) -timeout=20 \
	  -rss_limit_mb=2048 -print_final_stats=1 -dict=fuzz/weights.dict \
	  $(if $(FUZZ_RUNS),-runs=$(FUZZ_RUNS)) -artifact_prefix=$(FUZZ_DIR)/ $(FUZZ_DIR)/corpus \
	  $(FUZZ_DIR)/seeds

# The CLI's PPM reader; FUZZ_RUNS=N stops after N executions instead of FUZZ_SECONDS.
fuzz-run-ppm: $(FUZZ_DIR)/fuzz_ppm
	@rm -rf $(FUZZ_DIR)/ppm-seeds && mkdir -p $(FUZZ_DIR)/ppm-corpus
	sh fuzz/ppm_seeds.sh $(FUZZ_DIR)/ppm-seeds
	$(FUZZ_DIR)/fuzz_ppm -max_total_time=$(FUZZ_SECONDS) $(if $(FUZZ_RUNS),-runs=$(FUZZ_RUNS)) \
	  -max_len=4096 -timeout=20 -rss_limit_mb=2048 -print_final_stats=1 -dict=fuzz/ppm.dict \
	  -artifact_prefix=$(FUZZ_DIR)/ppm- $(FUZZ_DIR)/ppm-corpus $(FUZZ_DIR)/ppm-seeds

# Plans (pydnet_options.plan), from a few valid ones.
fuzz-run-plan: $(FUZZ_DIR)/fuzz_plan
	@rm -rf $(FUZZ_DIR)/plan-seeds && mkdir -p $(FUZZ_DIR)/plan-seeds $(FUZZ_DIR)/plan-corpus
	printf 'pyramid.conv1b=winograd4,L1.estimator.disp3=winograd6,pyramid.conv5b=winograd2' > $(FUZZ_DIR)/plan-seeds/algorithms
	printf 'L1.estimator=rows6,pyramid.conv1=rows2,L2.estimator=whole' > $(FUZZ_DIR)/plan-seeds/bands
	printf 'L1.disparity=winograd4,L3.estimator=rows4,pyramid.conv2a=im2col' > $(FUZZ_DIR)/plan-seeds/mixed
	$(FUZZ_DIR)/fuzz_plan -max_total_time=$(FUZZ_SECONDS) $(if $(FUZZ_RUNS),-runs=$(FUZZ_RUNS)) \
	  -max_len=2100 -timeout=20 -rss_limit_mb=2048 -print_final_stats=1 -dict=fuzz/plan.dict \
	  -artifact_prefix=$(FUZZ_DIR)/plan- $(FUZZ_DIR)/plan-corpus $(FUZZ_DIR)/plan-seeds

clean:
	rm -rf $(BUILD)

-include $(LIB_OBJECTS:.o=.d) $(FUZZ_OBJECTS:.o=.d)
