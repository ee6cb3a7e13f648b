#!/bin/sh
# cli_test.sh PYDNET MAKE_WEIGHTS WORKDIR: the pydnet CLI on generated weights and pictures, and
# each kind of bad input: an exit status (1 or 2, never a signal) and a message on stderr.
# $RUN prefixes every target binary (e.g. "qemu-aarch64 -L /usr/aarch64-linux-gnu").
# Prints "cli_test: N passed, N failed"; exits 1 if any failed.
set -u
pydnet=$1
make_weights=$2
dir=$3
RUN=${RUN:-}
mkdir -p "$dir"
passed=0
failed=0

ok() { passed=$((passed + 1)); printf "[ OK ] cli: %s\n" "$1"; }
ko() { failed=$((failed + 1)); printf "[FAIL] cli: %s\n" "$1"; }

# expect STATUS MESSAGE-WORD NAME -- ARGS...: the exit status and a stderr word
expect() {
    want=$1 word=$2 name=$3
    shift 4
    $RUN "$pydnet" "$@" > "$dir/out.txt" 2> "$dir/err.txt"
    got=$?
    if [ "$got" -ne "$want" ]; then
        ko "$name: exit status $got, expected $want ($(head -c 300 "$dir/err.txt"))"
    elif [ -n "$word" ] && ! grep -qi -- "$word" "$dir/err.txt"; then
        ko "$name: stderr does not mention '$word': $(head -c 300 "$dir/err.txt")"
    else
        ok "$name"
    fi
}

$RUN "$make_weights" small "$dir/small.bin" --seed 1 || exit 1
$RUN "$make_weights" --ppm 48x80 "$dir/frame.ppm" --seed 5 || exit 1

expect 0 "" "--version" -- --version
expect 0 "" "--help" -- --help
expect 0 "" "PFM output" -- -w "$dir/small.bin" -i "$dir/frame.ppm" -o "$dir/d.pfm" --level 2 --threads 2
expect 0 "" "PGM output" -- -w "$dir/small.bin" -i "$dir/frame.ppm" -o "$dir/d.pgm" --level=2 -q
expect 0 "" "--size, --repeat, --stats, --isa scalar" -- -w "$dir/small.bin" -i "$dir/frame.ppm" \
    -o "$dir/s.pfm" --size 32x64 --repeat 3 --stats --isa scalar

# The outputs: PFM header and size (48x80 floats + header), PGM header and size.
pfm_header=$(printf 'Pf\n80 48\n-1.0\n' | wc -c)
if head -c 3 "$dir/d.pfm" | grep -q "Pf" && [ "$(wc -c < "$dir/d.pfm")" -eq $((48 * 80 * 4 + pfm_header)) ]; then
    ok "PFM header and size"
else
    ko "PFM header and size: $(wc -c < "$dir/d.pfm") bytes"
fi
if head -c 2 "$dir/d.pgm" | grep -q "P5" && [ "$(wc -c < "$dir/d.pgm")" -eq $((48 * 80 * 2 + 15)) ]; then
    ok "PGM header and size"
else
    ko "PGM header and size: $(wc -c < "$dir/d.pgm") bytes"
fi
if grep -q "inference median" "$dir/out.txt" && grep -q "peak resident memory" "$dir/out.txt"; then
    ok "--repeat prints the median, --stats the peak memory"
else
    ko "--repeat / --stats output: $(cat "$dir/out.txt")"
fi
# A relative depth (conv head) spans its own range in the PGM, 0 (farthest) to 65535 (nearest).
$RUN "$make_weights" small_conv "$dir/conv.bin" --seed 1 || exit 1
expect 0 "" "PGM output of a relative-depth model" -- -w "$dir/conv.bin" -i "$dir/frame.ppm" \
    -o "$dir/c.pgm" -q
range=$(od -An -v -tu2 --endian=big -j 15 "$dir/c.pgm" | tr -s ' ' '\n' | sed '/^$/d' | sort -n |
    sed -n '1p;$p' | tr '\n' ' ')
if [ "$range" = "0 65535 " ]; then
    ok "relative-depth PGM spans 0..65535"
else
    ko "relative-depth PGM range: $range"
fi

# Bad command lines: 2.
w="$dir/small.bin"
i="$dir/frame.ppm"
expect 2 "required" "no arguments" --
expect 2 "unknown option" "unknown option" -- --frobnicate
expect 2 "level" "level 0" -- -w "$w" -i "$i" -o "$dir/x.pfm" --level 0
expect 2 "level" "level not a number" -- -w "$w" -i "$i" -o "$dir/x.pfm" --level one
expect 2 "levels 1..4" "level beyond the model" -- -w "$w" -i "$i" -o "$dir/x.pfm" --level 5
expect 2 "threads" "negative threads" -- -w "$w" -i "$i" -o "$dir/x.pfm" --threads -1
expect 2 "isa" "unknown isa" -- -w "$w" -i "$i" -o "$dir/x.pfm" --isa sse9
expect 2 "size" "bad size" -- -w "$w" -i "$i" -o "$dir/x.pfm" --size 30x64
expect 2 "size" "malformed size" -- -w "$w" -i "$i" -o "$dir/x.pfm" --size 32
expect 2 "repeat" "repeat 0" -- -w "$w" -i "$i" -o "$dir/x.pfm" --repeat 0
expect 2 ".pfm or .pgm" "unknown output extension" -- -w "$w" -i "$i" -o "$dir/x.png"
expect 2 "needs a value" "missing option value" -- -w "$w" -i

# Bad input images: 2.
expect 2 "cannot open" "missing input" -- -w "$w" -i "$dir/none.ppm" -o "$dir/x.pfm"
printf 'GIF89a' > "$dir/bad.ppm"
expect 2 "not a PPM" "not a PPM" -- -w "$w" -i "$dir/bad.ppm" -o "$dir/x.pfm"
printf 'P5\n4 4\n255\n0123456789abcdef' > "$dir/gray.ppm"
expect 2 "PGM" "grayscale PGM" -- -w "$w" -i "$dir/gray.ppm" -o "$dir/x.pfm"
printf 'P6\n4 4\n65535\n' > "$dir/deep.ppm"
expect 2 "maxval" "16-bit PPM" -- -w "$w" -i "$dir/deep.ppm" -o "$dir/x.pfm"
printf 'P6\n4 4\n255\nabc' > "$dir/short.ppm"
expect 2 "truncated" "truncated PPM" -- -w "$w" -i "$dir/short.ppm" -o "$dir/x.pfm"
printf 'P6\n0 4\n255\n' > "$dir/empty.ppm"
expect 2 "pixels a side" "zero width" -- -w "$w" -i "$dir/empty.ppm" -o "$dir/x.pfm"
printf 'P6\n99999999999 4\n255\n' > "$dir/huge.ppm"
expect 2 "" "absurd width" -- -w "$w" -i "$dir/huge.ppm" -o "$dir/x.pfm"
printf 'P6\n# a comment\n2 1\n255\n\377\000\000\000\377\000' > "$dir/comment.ppm"
expect 0 "" "PPM with a comment" -- -w "$w" -i "$dir/comment.ppm" -o "$dir/c.pfm" -q
printf 'P3\n2 1\n255\n255 0 0  0 255 0\n' > "$dir/ascii.ppm"
expect 0 "" "ASCII P3 PPM" -- -w "$w" -i "$dir/ascii.ppm" -o "$dir/a.pfm" -q
printf 'P3\n2 1\n255\n255 0 0 0 300 0\n' > "$dir/ascii_bad.ppm"
expect 2 "maxval" "P3 sample above maxval" -- -w "$w" -i "$dir/ascii_bad.ppm" -o "$dir/x.pfm"

# The Netpbm header grammar: whitespace (blank, TAB, CR, LF) and '#' comments to the end of the
# line, anywhere whitespace may be (right after a number too), and no other separator. Each
# spelling of the same picture must give the same disparity, byte for byte.
rgb='\377\000\000\000\377\000'
printf "P6\n2 1\n255\n$rgb" > "$dir/plain.ppm"
expect 0 "" "plain 2x1 PPM" -- -w "$w" -i "$dir/plain.ppm" -o "$dir/plain.pfm" -q
same() {
    name=$1
    $RUN "$pydnet" -w "$w" -i "$dir/variant.ppm" -o "$dir/variant.pfm" -q 2> "$dir/err.txt"
    got=$?
    if [ "$got" -ne 0 ]; then
        ko "$name: exit status $got ($(head -c 300 "$dir/err.txt"))"
    elif ! cmp -s "$dir/plain.pfm" "$dir/variant.pfm"; then
        ko "$name: a different disparity from the plain header's"
    else
        ok "$name"
    fi
}
printf "P6 2 1 255\n$rgb" > "$dir/variant.ppm"
same "PPM header on one line"
printf "P6\t2\r1\n255 $rgb" > "$dir/variant.ppm"
same "PPM header with TAB, CR and one blank before the raster"
printf "P6#a\n2#b\n1#c\n255#d\n$rgb" > "$dir/variant.ppm"
same "PPM comments right after the magic and each number"
printf "P6\n# one\n\n# two\n 2 # three\n1 255\n$rgb" > "$dir/variant.ppm"
same "PPM comment lines and comments after blanks"
printf "P6\n2#cr\r1\n255\n$rgb" > "$dir/variant.ppm"
same "PPM comment ended by CR"
printf "P3\n2 1 255\n255 0 0#red\n0\t255\r0" > "$dir/variant.ppm"
same "P3 with a comment after a sample and no newline at the end"
for bad in 'P6\n2x1,255\n' 'P62 1 255\n' 'P6\n+2 1\n255\n' 'P6\n2\v1\n255\n' 'P6\n2 1 255' \
           'P6\n2 1\n255x' 'P6\n2 1\n#c' 'P6\n2;1\n255\n'; do
    printf "$bad$rgb" > "$dir/variant.ppm"
    expect 2 "malformed" "PPM header '$bad' refused" -- -w "$w" -i "$dir/variant.ppm" -o "$dir/x.pfm"
done
printf 'P3\n2 1 255\n255,0,0 0 255 0\n' > "$dir/variant.ppm"
expect 2 "followed by" "P3 samples separated by commas" -- -w "$w" -i "$dir/variant.ppm" \
    -o "$dir/x.pfm"

# Bad weights: 1.
expect 1 "cannot open" "missing weights" -- -w "$dir/none.bin" -i "$i" -o "$dir/x.pfm"
expect 1 "MAGIC" "not a weights file" -- -w "$i" -i "$i" -o "$dir/x.pfm"
head -c 1000 "$w" > "$dir/cut.bin"
expect 1 "TRUNCATED" "truncated weights" -- -w "$dir/cut.bin" -i "$i" -o "$dir/x.pfm"
expect 1 "cannot create" "unwritable output" -- -w "$w" -i "$i" -o "$dir/no/such/dir/x.pfm"

# Failures while writing: nothing partial left, nothing that was there destroyed.
mkdir -p "$dir/out_dir.pfm"
expect 1 "folder" "output path is a folder" -- -w "$w" -i "$i" -o "$dir/out_dir.pfm"
expect 2 "cannot read the input" "input is a folder" -- -w "$w" -i "$dir" -o "$dir/x.pfm"
ln -sf /dev/full "$dir/full.pfm"
expect 1 "cannot write the output" "output on a full device" -- -w "$w" -i "$i" -o "$dir/full.pfm"
if [ -L "$dir/full.pfm" ]; then ok "a device at the output path is left in place"; else
    ko "the device link at the output path is gone"; fi
$RUN "$pydnet" -w "$w" -i "$i" -o "$dir/keep.pfm" -q && cp "$dir/keep.pfm" "$dir/keep.orig"
if [ -z "$RUN" ]; then # (ulimit -f under an emulator limits the emulator's own files too)
    (ulimit -f 1; "$pydnet" -w "$w" -i "$i" -o "$dir/keep.pfm" -q) 2> "$dir/err.txt"
    got=$?
    if [ "$got" -eq 1 ] && grep -q "cannot write the output" "$dir/err.txt" &&
       cmp -s "$dir/keep.pfm" "$dir/keep.orig" && [ -z "$(ls "$dir" | grep 'keep.pfm.')" ]; then
        ok "a write past the file size limit keeps the old output and leaves no partial file"
    else
        ko "write past the file size limit: exit $got, $(head -c 300 "$dir/err.txt"), $(ls "$dir" | grep keep)"
    fi
fi
ln -sf keep.orig "$dir/link.pfm"
expect 0 "" "output through a symbolic link" -- -w "$w" -i "$dir/comment.ppm" -o "$dir/link.pfm" -q
if [ -L "$dir/link.pfm" ] && cmp -s "$dir/keep.orig" "$dir/c.pfm"; then
    ok "the link's target is replaced, the link kept"
else
    ko "output through a link: $(ls -l "$dir/link.pfm")"
fi
$RUN "$pydnet" --version > /dev/full 2> "$dir/err.txt"
got=$?
if [ "$got" -eq 1 ] && grep -q "standard output" "$dir/err.txt"; then
    ok "a failed write to stdout is a failure"
else
    ko "stdout on a full device: exit $got, $(head -c 300 "$dir/err.txt")"
fi
rm -f "$dir/w.fifo" && mkfifo "$dir/w.fifo"
limit=$(command -v timeout > /dev/null && echo "timeout 60")
$limit $RUN "$pydnet" -w "$dir/w.fifo" -i "$i" -o "$dir/x.pfm" --plan measure 2> "$dir/err.txt"
got=$?
if [ "$got" -eq 1 ] && grep -q "regular file" "$dir/err.txt"; then
    ok "--plan measure refuses a FIFO for weights at once"
else
    ko "--plan measure with a FIFO for weights: exit $got (124: it hung), $(head -c 300 "$dir/err.txt")"
fi

echo "cli_test: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
