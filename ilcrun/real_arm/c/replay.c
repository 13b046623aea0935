/* replay: a measured-trial CSV (the columns `ilcrun learn` reads and `ilcrun export` writes) through the C
 * controller (written by `ilcrun codegen`; see ilc_controller.h).
 *
 *   replay [--csv-feedforward] TRIAL.csv
 *
 * At every sample k it calls ilc_controller_step(k, q_k, q'_k, y''_{k-1}) (or ilc_controller_step_ddq with
 * q''_{k-1} when the CSV has no ddy_* columns) and prints exactly two lines:
 *
 *   max_abs_diff X    the largest |u_C - u_logged| over the trial and the inputs [N m or N]
 *   us_per_call Y     the median time of one call [us], clock_gettime(CLOCK_MONOTONIC) around each call, over
 *                     the trial replayed until at least REPLAY_MIN_CALLS calls (the differences of every pass count)
 *
 * The feedforward is the table built in, and the CSV's u_ff_* columns must equal it (to 1e-9 max(1, |w|): the
 * trial the code was generated for); --csv-feedforward uses the CSV's u_ff_* columns as the table instead
 * (ilc_controller_init with a table). Bad input (a file that cannot be read, a column of another arm, a missing or
 * unknown column, a cell that is not a finite number, another number of samples or another time grid): one line on
 * stderr, exit 2. A controller error at a sample: one line, exit 1. A difference above REPLAY_NOTE_REL (1e-6) of
 * max(1, max|u_logged|) adds one note on stderr (the trial was not run by this controller, e.g. a trial 0 of the
 * same u0 under other gains); the two lines and exit 0 stay.
 */
#define _POSIX_C_SOURCE 200809L
#include "ilc_controller.h"

#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define REPLAY_MIN_CALLS 20000L
/* above this fraction of max(1, max|u_logged|) the difference gets a note on stderr (exit status unchanged) */
#define REPLAY_NOTE_REL 1e-6
#define REPLAY_MAX_BYTES (512L << 20)

static const char *g_path = "replay";

static void fail(int code, const char *fmt, ...) {
    va_list ap;
    fprintf(stderr, "replay: %s: ", g_path);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fputc('\n', stderr);
    exit(code);
}

static void *grow(void *p, size_t bytes) {
    void *q = realloc(p, bytes ? bytes : 1);
    if (!q) fail(2, "out of memory");
    return q;
}

static char *read_all(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    char *buf = NULL;
    size_t n = 0, cap = 0, got;
    if (!f) fail(2, "cannot open (%s)", strerror(errno));
    for (;;) {
        if (cap - n < 65536) {
            cap = cap ? 2 * cap : 65536;
            if (cap > (size_t)REPLAY_MAX_BYTES + 65536) {
                fclose(f);
                fail(2, "larger than %ld bytes; at most that is read", REPLAY_MAX_BYTES);
            }
            buf = grow(buf, cap + 1);
        }
        got = fread(buf + n, 1, cap - n, f);
        n += got;
        if (got == 0) break;
    }
    if (ferror(f)) {
        fclose(f);
        fail(2, "cannot read (%s)", strerror(errno));
    }
    fclose(f);
    if (memchr(buf, '\0', n)) fail(2, "not a text file (it holds a NUL byte)");
    buf[n] = '\0';
    *len = n;
    return buf;
}

static char *trim(char *s) {
    char *e;
    while (*s == ' ' || *s == '\t') ++s;
    e = s + strlen(s);
    while (e > s && (e[-1] == ' ' || e[-1] == '\t' || e[-1] == '\r')) --e;
    *e = '\0';
    return s;
}

/* a decimal number: [+-] digits [. digits] [(e|E) [+-] digits], at least one digit before the exponent */
static int strict_number(const char *s, double *out) {
    const char *p = s;
    int digits = 0;
    char *end;
    if (*p == '+' || *p == '-') ++p;
    while (*p >= '0' && *p <= '9') ++p, ++digits;
    if (*p == '.') {
        ++p;
        while (*p >= '0' && *p <= '9') ++p, ++digits;
    }
    if (!digits) return 0;
    if (*p == 'e' || *p == 'E') {
        int ed = 0;
        ++p;
        if (*p == '+' || *p == '-') ++p;
        while (*p >= '0' && *p <= '9') ++p, ++ed;
        if (!ed) return 0;
    }
    if (*p != '\0') return 0;
    *out = strtod(s, &end);
    return *end == '\0' && isfinite(*out);
}

/* the columns this controller's arm can have; index into the known[] table */
enum { C_T, C_Q, C_DQ, C_DDQ, C_U, C_UFF, C_Y, C_DY, C_DDY, C_KINDS };
static const char *const PREFIX[C_KINDS] = {"t", "q_", "dq_", "ddq_", "u_", "u_ff_", "y_", "dy_", "ddy_"};

typedef struct {
    char name[160];
    int kind, index, column; /* column: its position in the CSV, -1 absent */
} known_col;

static int n_known = 0;
static known_col known[1 + 3 * ILC_NQ + 2 * ILC_M + 3 * ILC_P];

static void add_known(int kind, int index, const char *suffix) {
    known_col *c = &known[n_known++];
    snprintf(c->name, sizeof c->name, "%s%s", PREFIX[kind], suffix);
    c->kind = kind;
    c->index = index;
    c->column = -1;
}

static int find_known(int kind, int index) {
    int i;
    for (i = 0; i < n_known; ++i)
        if (known[i].kind == kind && known[i].index == index) return known[i].column;
    return -1;
}

static void names(char *buf, size_t cap, const char *const *list, int n) {
    int i;
    buf[0] = '\0';
    for (i = 0; i < n; ++i) {
        size_t l = strlen(buf);
        snprintf(buf + l, cap - l, "%s%s", i ? ", " : "", list[i]);
    }
}

/* every column of a block (kind, 0 .. n-1) given, or none: returns 1 / 0 */
static int block(int kind, int n, const char *what) {
    int i, have = 0;
    for (i = 0; i < n; ++i) have += find_known(kind, i) >= 0;
    if (have && have < n) {
        for (i = 0; i < n; ++i)
            if (find_known(kind, i) < 0) {
                int j;
                for (j = 0; j < n_known; ++j)
                    if (known[j].kind == kind && known[j].index == i)
                        fail(2, "column '%s' is missing: %s are given for all or none", known[j].name, what);
            }
    }
    return have == n && n > 0;
}

static int cmp_long(const void *a, const void *b) {
    long x = *(const long *)a, y = *(const long *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    int csv_ff = 0, i, k, ncol = 0, cap_rows = 0, nrows = 0, use_ddy, use_ddq;
    char *text, *line, *next, **header = NULL;
    size_t len;
    double *data = NULL;
    int ln = 0, *lines = NULL;
    char jn[4096], an[4096];
    const char *file = NULL;

    for (i = 1; i < argc; ++i) {
        if (!strcmp(argv[i], "--csv-feedforward")) csv_ff = 1;
        else if (!strcmp(argv[i], "-h") || !strcmp(argv[i], "--help")) {
            printf("usage: replay [--csv-feedforward] TRIAL.csv\n"
                   "Replays a measured-trial CSV (ilcrun export / ilcrun learn columns) through the C controller;\n"
                   "prints 'max_abs_diff X' (largest |u_C - u_logged|) and 'us_per_call Y' (median time per call).\n"
                   "--csv-feedforward: use the CSV's u_ff_* columns as the feedforward table, not the built-in one.\n");
            return 0;
        } else if (argv[i][0] == '-' && argv[i][1] != '\0') {
            fprintf(stderr, "replay: unknown option '%s' (usage: replay [--csv-feedforward] TRIAL.csv)\n", argv[i]);
            return 2;
        } else if (file) {
            fprintf(stderr, "replay: one TRIAL.csv expected, got '%s' and '%s'\n", file, argv[i]);
            return 2;
        } else file = argv[i];
    }
    if (!file) {
        fprintf(stderr, "replay: no TRIAL.csv given (usage: replay [--csv-feedforward] TRIAL.csv)\n");
        return 2;
    }
    g_path = file;
    names(jn, sizeof jn, ilc_joint_names, ILC_NQ);
    names(an, sizeof an, ilc_actuated_names, ILC_M);

    add_known(C_T, 0, "");
    for (i = 0; i < ILC_NQ; ++i) add_known(C_Q, i, ilc_joint_names[i]);
    for (i = 0; i < ILC_NQ; ++i) add_known(C_DQ, i, ilc_joint_names[i]);
    for (i = 0; i < ILC_NQ; ++i) add_known(C_DDQ, i, ilc_joint_names[i]);
    for (i = 0; i < ILC_M; ++i) add_known(C_U, i, ilc_actuated_names[i]);
    for (i = 0; i < ILC_M; ++i) add_known(C_UFF, i, ilc_actuated_names[i]);
    for (i = 0; i < ILC_P; ++i) {
        char s[16];
        snprintf(s, sizeof s, "%d", i);
        add_known(C_Y, i, s);
        add_known(C_DY, i, s);
        add_known(C_DDY, i, s);
    }

    text = read_all(file, &len);
    line = text;
    if ((unsigned char)line[0] == 0xEF && (unsigned char)line[1] == 0xBB && (unsigned char)line[2] == 0xBF) line += 3;
    for (; line && *line; line = next) {
        char *s, *cell;
        int c;
        next = strchr(line, '\n');
        if (next) *next++ = '\0';
        ++ln;
        s = trim(line);
        if (!*s || *s == '#') continue;
        if (!header) {
            for (cell = s;; ++ncol) {
                char *comma = strchr(cell, ',');
                if (comma) *comma = '\0';
                header = grow(header, sizeof(char *) * (size_t)(ncol + 1));
                header[ncol] = trim(cell);
                if (!comma) {
                    ++ncol;
                    break;
                }
                cell = comma + 1;
            }
            for (c = 0; c < ncol; ++c) {
                int j, hit = -1;
                if (!header[c][0]) fail(2, "line %d: an empty column name in the header", ln);
                for (j = 0; j < c; ++j)
                    if (!strcmp(header[j], header[c])) fail(2, "line %d: column '%s' appears twice in the header",
                                                            ln, header[c]);
                for (j = 0; j < n_known; ++j)
                    if (!strcmp(known[j].name, header[c])) hit = j;
                if (hit < 0)
                    fail(2, "column '%s' is not a column of a measured trial of this controller's arm (joints: %s; "
                            "actuated: %s; outputs 0 .. %d): a trial of another arm?", header[c], jn, an, ILC_P - 1);
                known[hit].column = c;
            }
            continue;
        }
        if (nrows == cap_rows) {
            cap_rows = cap_rows ? 2 * cap_rows : 1024;
            data = grow(data, sizeof(double) * (size_t)cap_rows * (size_t)ncol);
            lines = grow(lines, sizeof(int) * (size_t)cap_rows);
        }
        c = 0;
        for (cell = s;; ++c) {
            char *comma = strchr(cell, ',');
            char *v;
            if (comma) *comma = '\0';
            v = trim(cell);
            if (c >= ncol) fail(2, "line %d: more values than the header's %d columns", ln, ncol);
            if (!strict_number(v, &data[(size_t)nrows * ncol + c]))
                fail(2, "line %d: column '%s': '%.40s' is not a finite decimal number", ln, header[c], v);
            if (!comma) break;
            cell = comma + 1;
        }
        if (c + 1 != ncol) fail(2, "line %d: %d values; the header has %d columns", ln, c + 1, ncol);
        lines[nrows++] = ln;
    }
    if (!header) fail(2, "no header line (the first line that is not a '#' comment names the columns)");
    for (i = 0; i < n_known; ++i) {
        int kind = known[i].kind;
        if ((kind == C_T || kind == C_Q || kind == C_DQ || kind == C_U || kind == C_UFF) && known[i].column < 0)
            fail(2, "column '%s' is missing (this controller's arm has joints %s and actuated %s; required: t, q_*, "
                    "dq_*, u_*, u_ff_*): a trial of another arm?", known[i].name, jn, an);
    }
    use_ddq = block(C_DDQ, ILC_NQ, "accelerations ddq_*");
    use_ddy = block(C_DDY, ILC_P, "output accelerations ddy_*");
    block(C_Y, ILC_P, "outputs y_*");
    block(C_DY, ILC_P, "output velocities dy_*");
    if (ILC_NEEDS_DDY && !use_ddy && !use_ddq)
        fail(2, "loop previous_step reads the measured y'' of the previous sample: give the columns ddy_* or ddq_*");
    if (nrows != ILC_N)
        fail(2, "%d samples; this controller's trial has %d (t = 0 to %g s in steps of dt = %g s)", nrows, ILC_N,
             (ILC_N - 1) * ILC_DT, ILC_DT);
    {
        int ct = find_known(C_T, 0);
        for (k = 0; k < nrows; ++k) {
            double t = data[(size_t)k * ncol + ct];
            if (fabs(t - k * ILC_DT) > 1e-6 * ILC_DT)
                fail(2, "line %d: column 't': t = %.17g s at sample %d; the controller's grid has %.17g s there "
                        "(t_k = k dt, dt = %g s)", lines[k], t, k, k * ILC_DT, ILC_DT);
        }
    }
    {
        double *w = grow(NULL, sizeof(double) * ILC_N * ILC_M);
        double *qk = grow(NULL, sizeof(double) * ILC_NQ), *dqk = grow(NULL, sizeof(double) * ILC_NQ);
        double *acc = grow(NULL, sizeof(double) * (ILC_NQ > ILC_P ? ILC_NQ : ILC_P));
        double u[ILC_M], maxdiff = 0.0, umax = 0.0;
        long passes = (REPLAY_MIN_CALLS + ILC_N - 1) / ILC_N, p, ncalls = 0, *ns;
        ilc_controller_state st;
        int rc;
        for (k = 0; k < ILC_N; ++k)
            for (i = 0; i < ILC_M; ++i) {
                double v = data[(size_t)k * ncol + find_known(C_UFF, i)], b = ilc_feedforward_table[k * ILC_M + i];
                w[k * ILC_M + i] = v;
                if (!csv_ff && fabs(v - b) > 1e-9 * (fabs(b) > 1.0 ? fabs(b) : 1.0))
                    fail(2, "line %d: column 'u_ff_%s' = %.17g differs from the feedforward built in (%.17g, %s); "
                            "replay the trial the code was generated for, or pass --csv-feedforward", lines[k],
                         ilc_actuated_names[i], v, b, ILC_SOURCE_TRIAL);
            }
        rc = ilc_controller_init(&st, csv_ff ? w : NULL);
        if (rc != ILC_OK) fail(2, "ilc_controller_init: %s", ilc_error_message(rc));
        if (passes < 1) passes = 1;
        ns = grow(NULL, sizeof(long) * (size_t)(passes * ILC_N));
        for (p = 0; p < passes; ++p) {
            ilc_controller_reset(&st);
            for (k = 0; k < ILC_N; ++k) {
                const double *row = data + (size_t)k * ncol, *prev = k ? data + (size_t)(k - 1) * ncol : NULL;
                const double *a = NULL;
                struct timespec t0, t1;
                for (i = 0; i < ILC_NQ; ++i) {
                    qk[i] = row[find_known(C_Q, i)];
                    dqk[i] = row[find_known(C_DQ, i)];
                }
                if (prev && ILC_NEEDS_DDY) {
                    if (use_ddy)
                        for (i = 0; i < ILC_P; ++i) acc[i] = prev[find_known(C_DDY, i)];
                    else
                        for (i = 0; i < ILC_NQ; ++i) acc[i] = prev[find_known(C_DDQ, i)];
                    a = acc;
                }
                clock_gettime(CLOCK_MONOTONIC, &t0);
                rc = (ILC_NEEDS_DDY && !use_ddy) ? ilc_controller_step_ddq(&st, k, qk, dqk, a, u)
                                                 : ilc_controller_step(&st, k, qk, dqk, a, u);
                clock_gettime(CLOCK_MONOTONIC, &t1);
                if (rc != ILC_OK) {
                    fail(1, "line %d: sample %d (t = %g s): %s", lines[k], k, k * ILC_DT, ilc_error_message(rc));
                }
                ns[ncalls++] = (long)(t1.tv_sec - t0.tv_sec) * 1000000000L + (long)(t1.tv_nsec - t0.tv_nsec);
                for (i = 0; i < ILC_M; ++i) {
                    double d = fabs(u[i] - row[find_known(C_U, i)]);
                    if (!(d <= maxdiff)) maxdiff = d;
                    if (fabs(row[find_known(C_U, i)]) > umax) umax = fabs(row[find_known(C_U, i)]);
                }
            }
        }
        qsort(ns, (size_t)ncalls, sizeof(long), cmp_long);
        printf("max_abs_diff %.6g\n", maxdiff);
        printf("us_per_call %.6g\n",
               (ncalls % 2 ? (double)ns[ncalls / 2] : 0.5 * ((double)ns[ncalls / 2 - 1] + (double)ns[ncalls / 2])) /
                   1e3);
        if (!(maxdiff <= REPLAY_NOTE_REL * (umax > 1.0 ? umax : 1.0)))
            fprintf(stderr, "replay: note: %s: the logged u departs from this controller's by %.3g (%.2g of "
                            "max|u| = %.4g): this trial was not run by this controller (other gains, loop, "
                            "limits or model), or its u was logged after another stage (rounding, saturation)\n",
                    g_path, maxdiff, umax > 0 ? maxdiff / umax : HUGE_VAL, umax);
    }
    return 0;
}
