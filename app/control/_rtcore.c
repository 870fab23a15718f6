/* The real-time core: the cyclic CANopen exchange of the six CiA 402 drives and the CiA 401 I/O node, and the
 * checks and the stop that must not wait for anything, on a thread of its own that never takes the GIL.
 *
 * Each period (absolute-time sleeps on CLOCK_MONOTONIC, SCHED_FIFO where allowed): drain the descriptor
 * (TPDOs, heartbeats, EMCY, error frames; every other frame goes to the pass-through queue), check every fault
 * source, compute and check the setpoints (hold, the buffer Python sampled ahead, the stop ramp), send SYNC,
 * then the RPDOs, our heartbeat and the valve outputs, then a bounded share of the frames Python queued (SDO,
 * NMT). SYNC goes first so that no controller sending by ID priority (SYNC 0x080 before RPDOs 0x20x) can put it
 * behind the setpoints: the RPDOs sent after SYNC k, inside the synchronous window (0x1007), are the targets
 * the drives latch at SYNC k+1, so a setpoint reaches a drive one period after it is computed. A late period is
 * not made up: the next SYNC is never sooner than one period after the last.
 *
 * The core supervises its host too: once the cell has called in (rt_host_alive, every step of the cell), a
 * silence longer than host_timeout is a fault and the controlled stop runs with the valves safe, rather than
 * the buffered motion playing on with the valves as last set.
 *
 * Python (app/control/rtcore.py, through ctypes, which releases the GIL for every call) hands in commands and
 * trajectories and reads a status snapshot; every call takes the core's mutex (priority inheritance) for a
 * copy, never for a computation. The same cycle runs stepped by the caller on a simulated clock (lockstep).
 *
 * It is the Python loop (app/control/loop.py) in C, mode for mode and check for check; the two are kept in step
 * by tests that run both.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/uio.h>
#include <time.h>
#include <unistd.h>

#ifndef RTCORE_SOURCE_SHA256
#define RTCORE_SOURCE_SHA256 "unknown"
#endif

#define MAXJ 8
#define MAXNODES 9
#define MAXWARN 32
#define RING 1024          /* pass-through frames each way */
#define EMCY_RING 64
#define TIMING_RING 65536
#define MISS_RING 65536
#define MAX_FRAMES_PER_POLL 256
#define FEEDBACK_DELAY 3   /* SYNC k, RPDO latched at SYNC k+1, sampled at SYNC k+2, read the cycle after */
#define PASS_PER_CYCLE 8   /* pass-through frames sent a cycle at most: SDO never crowds out the next RPDOs */
#define AGE_MAX 1000000000 /* age counters saturate here */
#define TOLERANCE 1e-3

#ifndef AF_CAN
#define AF_CAN 29
#endif
#ifndef SO_TIMESTAMPNS
#define SO_TIMESTAMPNS 35
#endif
#define CAN_EFF_FLAG 0x80000000u
#define CAN_RTR_FLAG 0x40000000u
#define CAN_ERR_FLAG 0x20000000u
#define CAN_ERR_BUSOFF 0x40u
#define FRAME_SIZE 16      /* struct can_frame: anything else on the descriptor is not a classic CAN frame */
#define SEND_RETRY_NS 50000 /* between tries of a send the transmit queue refused (EAGAIN, ENOBUFS) */

/* CiA 402 */
#define CW_DISABLE_VOLTAGE 0x0000
#define CW_QUICK_STOP 0x0002
#define CW_SHUTDOWN 0x0006
#define CW_SWITCH_ON 0x0007
#define CW_ENABLE_OPERATION 0x000F
#define CW_FAULT_RESET 0x0080
#define SW_FOLLOWING_ERROR (1 << 13)
enum { ST_NOT_READY, ST_SWITCH_ON_DISABLED, ST_READY, ST_SWITCHED_ON, ST_OPERATION_ENABLED, ST_QUICK_STOP_ACTIVE,
       ST_FAULT_REACTION, ST_FAULT };

/* Modes and fault kinds, named as app.control.loop.Mode and app.control.supervisor.FaultKind (rtcore.py reads
 * the names, rt_mode_name and rt_fault_name, not the numbers). */
enum { M_DISABLED, M_ENABLING, M_HOLDING, M_MOVING, M_STOPPING, M_FAULTED, M_DISABLING, M_COUNT };
enum { F_NONE, F_STOP_REQUEST, F_ESTOP, F_DRIVE_FAULT, F_EMCY, F_HEARTBEAT, F_FEEDBACK_LOST, F_FOLLOWING_ERROR,
       F_MISSED_DEADLINES, F_BUS_OFF, F_INVALID_SETPOINT, F_ENABLE_TIMEOUT, F_HOST_TIMEOUT, F_COUNT };
static const char *MODE_NAMES[M_COUNT] = {"disabled", "enabling", "holding", "moving", "stopping", "faulted",
                                          "disabling"};
static const char *FAULT_NAMES[F_COUNT] = {"", "stop_request", "estop", "drive_fault", "emcy", "heartbeat",
                                           "feedback_lost", "following_error", "missed_deadlines", "bus_off",
                                           "invalid_setpoint", "enable_timeout", "host_timeout"};
/* rt_play's answers */
enum { PLAY_TAKEN, PLAY_REFUSED, PLAY_TOO_LONG, PLAY_COUNT };
static const char *PLAY_NAMES[PLAY_COUNT] = {"taken", "refused: the mode takes no motion",
                                             "refused: longer than the core takes"};
#define DRIVE_STOP(k) ((k) == F_MISSED_DEADLINES || (k) == F_BUS_OFF)

struct frame { uint32_t id; uint8_t dlc; uint8_t pad[3]; uint8_t data[8]; }; /* Linux struct can_frame */

typedef struct {
    int32_t n;                 /* joints */
    int32_t nodes[MAXJ];
    int32_t io_node;           /* 0: the valves are not on the bus */
    int32_t master_node;
    double counts_per_rad[MAXJ], offset_counts[MAXJ];
    double lower[MAXJ], upper[MAXJ], velocity[MAXJ], acceleration[MAXJ];
    double following_error;
    int64_t period_ns, deadline_ns, heartbeat_timeout_ns, enable_timeout_ns, refresh_ns, nmt_grace_ns;
    int32_t heartbeat_every, feedback_timeout, max_missed, missed_window;
    int32_t send_sync;         /* 1: the core is the SYNC source */
    int32_t priority;          /* SCHED_FIFO; 0: normal */
    int32_t safe_clear;        /* output bits cleared on a fault (cylinder, belt) */
    int32_t io_estop_bit;      /* -1: not fitted */
    int32_t n_warnings;
    int32_t warnings[MAXWARN]; /* EMCY codes that are warnings when the error register is 0 */
    int32_t capacity;          /* samples a trajectory may have */
    int64_t host_timeout_ns;   /* the longest the host may go without calling in, once it has */
} rt_config;

/* What Python reads of the core, every field of it read. */
typedef struct {
    int32_t mode, fault_kind, also, died; /* also: every kind latched since the first (bit per kind) */
    int64_t fault_cycle, fault_time_ns, cycle, missed, count, tx_busy;
    double q_command[MAXJ], q_actual[MAXJ];
    int32_t statusword[MAXJ], feedback_age[MAXJ];
    int32_t outputs, inputs, inputs_age;
    int32_t mem_locked;        /* mlockall: 1 locked, 0 not asked yet, -errno refused */
    double bits;
    char fault_msg[256];
} rt_status;

typedef struct { int32_t node, code, reg, latched; } rt_emcy;

typedef struct {
    rt_config cfg;
    int fd;
    pthread_mutex_t mu;
    pthread_cond_t rx_cond;
    pthread_t thread;
    int stop;                  /* __atomic: the thread's loop reads it without the lock */
    int thread_on;
    int seeded;                /* rt_seed has run: frames from here on are the cycle's (boot's are not faults) */
    int closed;                /* the descriptor let go: nothing touches it again */
    int injectable;            /* the descriptor is no CAN_RAW socket: the twin's fault injection may run */
    int closing;               /* a disable was asked: it is carried out whatever latches meanwhile */
    int stamped;               /* the descriptor gives each frame its arrival time (SO_TIMESTAMPNS) */
    rt_status st;
    /* loop state */
    int n_nodes;
    int32_t node_ids[MAXNODES];
    int64_t heartbeat_ns[MAXNODES];
    int32_t nmt_state[MAXNODES];
    int64_t nmt_grace_until;   /* after a reset's NMT start: a heartbeat sent before it may still say pre-op,
                                * and a drive coming back to operational may not have sent its TPDO yet */
    int64_t disable_at;        /* closing after a fault the drives stop by themselves: disable from this cycle */
    int64_t host_calls;        /* bumped by the host each step of the cell (rt_host_alive) */
    int64_t host_seen_calls, host_seen_ns;
    int64_t send_by;           /* the cycle's own frames are on the wire by then, or the cycle failed */
    int64_t wall_offset_ns;    /* CLOCK_REALTIME − CLOCK_MONOTONIC, for the arrival stamps */
    int busy_inject;           /* fault injection: the next sends find the transmit queue full */
    int32_t position[MAXJ];
    int32_t controlwords[MAXJ];
    double hist[FEEDBACK_DELAY + 1][MAXJ];
    int hist_len;
    double hold[MAXJ];
    double *buf[2];
    int buf_len[2], active, pending, sample, moving_buf;
    double ramp_q[MAXJ], ramp_v0[MAXJ];
    int ramp_n, ramp_k, after_ramp;
    int64_t enable_deadline;
    int enabled_for;
    int64_t misses[MISS_RING];
    int miss_head, miss_len;
    int requested_outputs, sent_outputs;
    int64_t sent_outputs_ns;
    int bus_error;
    double max_step[MAXJ], max_step_change[MAXJ];
    int64_t stall_ns;          /* fault injection (__atomic): each cycle's frames leave this late */
    int64_t sync_sent_ns;      /* when this cycle's SYNC left */
    /* queues */
    struct frame rx[RING]; int64_t rx_ns[RING]; int rx_head, rx_len;
    struct frame tx[RING]; int tx_head, tx_len;
    rt_emcy emcy[EMCY_RING]; int emcy_head, emcy_len;
    int64_t t_due[TIMING_RING], t_start[TIMING_RING], t_end[TIMING_RING];
} core;

static int64_t mono_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void sleep_until(int64_t t) {
    struct timespec ts = {.tv_sec = t / 1000000000LL, .tv_nsec = t % 1000000000LL};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
}

static double frame_bits(int dlc) { return 47 + 8 * dlc * 1.2; }

static int state_of(int sw) {
    static const int table[8][3] = {{0x4F, 0x00, ST_NOT_READY}, {0x4F, 0x40, ST_SWITCH_ON_DISABLED},
                                    {0x6F, 0x21, ST_READY}, {0x6F, 0x23, ST_SWITCHED_ON},
                                    {0x6F, 0x27, ST_OPERATION_ENABLED}, {0x6F, 0x07, ST_QUICK_STOP_ACTIVE},
                                    {0x4F, 0x0F, ST_FAULT_REACTION}, {0x4F, 0x08, ST_FAULT}};
    for (int i = 0; i < 8; i++)
        if ((sw & table[i][0]) == table[i][1]) return table[i][2];
    return ST_NOT_READY;
}

static const char *STATE_NAMES[] = {"not ready to switch on", "switch on disabled", "ready to switch on",
                                    "switched on", "operation enabled", "quick stop active",
                                    "fault reaction active", "fault"};

static int towards_enabled(int state, int last_cw) {
    if (state == ST_FAULT) return (last_cw & CW_FAULT_RESET) ? CW_DISABLE_VOLTAGE : CW_FAULT_RESET;
    if (state == ST_SWITCH_ON_DISABLED) return CW_SHUTDOWN;
    if (state == ST_READY) return CW_SWITCH_ON;
    if (state == ST_SWITCHED_ON || state == ST_OPERATION_ENABLED || state == ST_QUICK_STOP_ACTIVE)
        return CW_ENABLE_OPERATION;
    return CW_DISABLE_VOLTAGE;
}

/* ---- the wire ------------------------------------------------------------------------------------------ */

static void nap_ns(int64_t ns) {
    struct timespec ts = {.tv_sec = 0, .tv_nsec = ns};
    nanosleep(&ts, NULL);
}

/* A transmit queue that is full for now (the socket's EAGAIN, the qdisc's ENOBUFS), not a bus that is gone. */
static int queue_full(int e) { return e == EAGAIN || e == EWOULDBLOCK || e == ENOBUFS; }

static ssize_t put(core *c, const struct frame *f) {
    if (c->busy_inject) { /* fault injection: the transmit queue full (negative: for good) */
        if (c->busy_inject > 0) c->busy_inject--;
        errno = ENOBUFS;
        return -1;
    }
    return send(c->fd, f, sizeof *f, MSG_DONTWAIT | MSG_NOSIGNAL);
}

/* One of the cycle's own frames. A full transmit queue is counted and tried again until the cycle's send_by;
 * only a frame still refused then, or a real failure (bus-off, the interface down, the wire gone), is a bus
 * fault. */
static int send_frame(core *c, uint32_t id, int dlc, const uint8_t *data) {
    struct frame f;
    memset(&f, 0, sizeof f);
    f.id = id;
    f.dlc = (uint8_t)dlc;
    if (dlc) memcpy(f.data, data, (size_t)dlc);
    for (;;) {
        if (put(c, &f) == (ssize_t)sizeof f) {
            c->st.bits += frame_bits(dlc);
            return 1;
        }
        int e = errno;
        if (queue_full(e)) {
            c->st.tx_busy++;
            if (mono_ns() < c->send_by) {
                nap_ns(SEND_RETRY_NS);
                continue;
            }
            if (!c->bus_error) c->bus_error = 4;
        } else if (!c->bus_error) {
            c->bus_error = 2;
        }
        return 0;
    }
}

static int node_index(core *c, int node) {
    for (int i = 0; i < c->n_nodes; i++)
        if (c->node_ids[i] == node) return i;
    return -1;
}

static int is_warning(core *c, int code, int reg) {
    if (reg != 0) return 0;
    for (int i = 0; i < c->cfg.n_warnings; i++)
        if (c->cfg.warnings[i] == code) return 1;
    return 0;
}

static void latch(core *c, int kind, int64_t now, const char *fmt, ...);

/* A frame that arrived at `now` (its arrival, where the descriptor stamps it). */
static void on_frame(core *c, const struct frame *f, int64_t now) {
    c->st.bits += frame_bits(f->dlc);
    if (f->id & CAN_ERR_FLAG) {
        if ((f->id & CAN_ERR_BUSOFF) && c->seeded) c->bus_error = 1;
        return;
    }
    uint32_t cob = f->id & 0x7FF;
    if (!(f->id & (CAN_EFF_FLAG | CAN_RTR_FLAG))) {
        int node = (int)(cob & 0x7F), fn = (int)(cob & 0x780);
        if (fn == 0x180) {
            for (int j = 0; j < c->cfg.n; j++)
                if (c->cfg.nodes[j] == node) {
                    if (f->dlc >= 6) {
                        c->st.statusword[j] = f->data[0] | f->data[1] << 8;
                        c->position[j] = (int32_t)((uint32_t)f->data[2] | (uint32_t)f->data[3] << 8 |
                                                   (uint32_t)f->data[4] << 16 | (uint32_t)f->data[5] << 24);
                        c->st.feedback_age[j] = 0;
                    }
                    return;
                }
            if (c->cfg.io_node && node == c->cfg.io_node) {
                if (f->dlc >= 1) {
                    c->st.inputs = f->data[0];
                    c->st.inputs_age = 0;
                }
                return;
            }
        } else if (fn == 0x080 && node != 0) {
            int i = node_index(c, node);
            if (i >= 0 && f->dlc == 8) {
                int code = f->data[0] | f->data[1] << 8, reg = f->data[2];
                int latched = c->seeded && (code & 0xFF00) && !is_warning(c, code, reg);
                if (latched)
                    latch(c, F_EMCY, now, "node %d: EMCY 0x%04X (error register 0x%02X)", node, code, reg);
                rt_emcy *e = &c->emcy[(c->emcy_head + c->emcy_len) % EMCY_RING];
                if (c->emcy_len < EMCY_RING) c->emcy_len++;
                else c->emcy_head = (c->emcy_head + 1) % EMCY_RING;
                e->node = node; e->code = code; e->reg = reg; e->latched = latched;
                return;
            }
        } else if (fn == 0x700) {
            int i = node_index(c, node);
            if (i >= 0 && f->dlc >= 1) {
                c->nmt_state[i] = f->data[0] & 0x7F;
                c->heartbeat_ns[i] = now;
            }
            /* and on to the pass-through queue: the boot waits for these */
        }
    }
    int k = (c->rx_head + c->rx_len) % RING;
    if (c->rx_len < RING) c->rx_len++;
    else c->rx_head = (c->rx_head + 1) % RING; /* no one takes them: the oldest go */
    c->rx[k] = *f;
    c->rx_ns[k] = now;
    pthread_cond_broadcast(&c->rx_cond);
}

/* One frame off the descriptor and when it arrived: the kernel's stamp where the descriptor gives one (on the
 * thread, where frames wait up to a period for the next drain), else `now`. */
static ssize_t take(core *c, struct frame *f, int64_t now, int64_t *at) {
    *at = now;
    if (!c->stamped || !c->thread_on) return recv(c->fd, f, sizeof *f, MSG_DONTWAIT);
    char control[64];
    struct iovec iov = {.iov_base = f, .iov_len = sizeof *f};
    struct msghdr m = {.msg_iov = &iov, .msg_iovlen = 1, .msg_control = control, .msg_controllen = sizeof control};
    ssize_t r = recvmsg(c->fd, &m, MSG_DONTWAIT);
    if (r <= 0) return r;
    for (struct cmsghdr *h = CMSG_FIRSTHDR(&m); h; h = CMSG_NXTHDR(&m, h))
        if (h->cmsg_level == SOL_SOCKET && h->cmsg_type == SO_TIMESTAMPNS) {
            struct timespec ts;
            memcpy(&ts, CMSG_DATA(h), sizeof ts);
            int64_t t = (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec - c->wall_offset_ns;
            if (t < now) *at = t;
        }
    return r;
}

static void drain(core *c, int64_t now) {
    struct frame f;
    int64_t at;
    if (c->closed) return;
    if (c->stamped) {
        struct timespec w;
        clock_gettime(CLOCK_REALTIME, &w);
        c->wall_offset_ns = (int64_t)w.tv_sec * 1000000000LL + w.tv_nsec - mono_ns();
    }
    for (int i = 0; i < MAX_FRAMES_PER_POLL; i++) {
        ssize_t r = take(c, &f, now, &at);
        if (r < 0) {
            if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR && c->seeded && !c->bus_error)
                c->bus_error = 3; /* receive failed: the interface down or the wire gone */
            return;
        }
        if (r == 0) return;
        if (r == FRAME_SIZE) on_frame(c, &f, at);
    }
}

/* The frames Python queued (SDO, NMT), after the cycle's own and at most PASS_PER_CYCLE of them: a full
 * transmit queue keeps the rest for the next cycle, and only a real failure is a bus fault. */
static void flush_tx(core *c) {
    for (int k = 0; c->tx_len && k < PASS_PER_CYCLE; k++) {
        struct frame *f = &c->tx[c->tx_head];
        if (put(c, f) != (ssize_t)sizeof *f) {
            if (queue_full(errno)) {
                c->st.tx_busy++;
            } else if (!c->bus_error) {
                c->bus_error = 2;
            }
            return; /* kept for the next cycle */
        }
        c->st.bits += frame_bits(f->dlc);
        c->tx_head = (c->tx_head + 1) % RING;
        c->tx_len--;
    }
}

/* ---- faults and the stop ------------------------------------------------------------------------------- */

static void velocity(core *c, double *q, double *v) {
    int n = c->cfg.n;
    double period = c->cfg.period_ns * 1e-9;
    for (int j = 0; j < n; j++) {
        q[j] = c->hist[c->hist_len - 1][j];
        v[j] = c->hist_len > 1 ? (q[j] - c->hist[c->hist_len - 2][j]) / period : 0.0;
    }
}

/* Periods a stop at the joints' acceleration limits takes from the last setpoints' speed (and where from). */
static int stop_periods(core *c, double *q, double *v) {
    double t_stop = 0.0, period = c->cfg.period_ns * 1e-9;
    if (c->hist_len < 1) return 0;
    velocity(c, q, v);
    for (int j = 0; j < c->cfg.n; j++) {
        double t = fabs(v[j]) / c->cfg.acceleration[j];
        if (t > t_stop) t_stop = t;
    }
    return (int)ceil(t_stop / period - 1e-9);
}

static void begin_ramp(core *c, int after) {
    double q[MAXJ], v[MAXJ];
    c->ramp_n = stop_periods(c, q, v);
    memcpy(c->ramp_q, q, sizeof(double) * c->cfg.n);
    memcpy(c->ramp_v0, v, sizeof(double) * c->cfg.n);
    c->ramp_k = 0;
    c->after_ramp = after;
    c->moving_buf = -1;
    c->st.mode = M_STOPPING;
}

/* The drives stop themselves: Quick Stop to every drive, on their own ramp (0x6085, our acceleration). A
 * disable (asked now or later) waits until that ramp has had its time and the drives' reports have caught up. */
static void drives_stop(core *c) {
    double q[MAXJ], v[MAXJ];
    c->st.mode = M_FAULTED;
    c->moving_buf = -1;
    c->disable_at = c->st.cycle + stop_periods(c, q, v) + FEEDBACK_DELAY + 1;
}

static void ramp_next(core *c, double *q) {
    int n = c->cfg.n;
    double period = c->cfg.period_ns * 1e-9;
    if (c->ramp_k < c->ramp_n) {
        c->ramp_k++;
        for (int j = 0; j < n; j++)
            c->ramp_q[j] += c->ramp_v0[j] * (1.0 - (double)c->ramp_k / c->ramp_n) * period;
    }
    memcpy(q, c->ramp_q, sizeof(double) * n);
}

/* The first cause latches, the valves go safe and the arm stops: our ramp, or the drives' own quick stop where
 * we cannot play one. A disable asked for (closing) is carried out whatever latches: the ramp still ends
 * disabled, a drives' stop goes on to disable them, a disable under way goes on. */
static void latch(core *c, int kind, int64_t now, const char *fmt, ...) {
    int m = c->st.mode;
    if (c->st.fault_kind != F_NONE) {
        c->st.also |= 1 << kind;
        if (DRIVE_STOP(kind) && m == M_STOPPING) drives_stop(c);
        return;
    }
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(c->st.fault_msg, sizeof c->st.fault_msg, fmt, ap);
    va_end(ap);
    c->st.fault_kind = kind;
    c->st.also = 1 << kind;
    c->st.fault_cycle = c->st.cycle;
    c->st.fault_time_ns = now;
    c->requested_outputs &= ~c->cfg.safe_clear;
    if (m == M_DISABLING || (m == M_DISABLED && c->closing)) {
        /* letting go already: the disable goes on */
    } else if (m == M_STOPPING && !DRIVE_STOP(kind)) {
        if (c->after_ramp != M_DISABLING) c->after_ramp = M_FAULTED;
    } else if (DRIVE_STOP(kind) || (m != M_HOLDING && m != M_MOVING) || c->hist_len < 2) {
        drives_stop(c);
    } else {
        begin_ramp(c, M_FAULTED);
    }
}

static void check(core *c, int64_t now, const int *states, const double *q_actual) {
    rt_config *s = &c->cfg;
    if (c->bus_error)
        latch(c, F_BUS_OFF, now, c->bus_error == 1   ? "bus-off (error frame)"
                                 : c->bus_error == 2 ? "send failed (bus-off?)"
                                 : c->bus_error == 4 ? "setpoints not sent within the deadline: the transmit "
                                                       "queue stayed full (txqueuelen of the interface?)"
                                                     : "receive failed (the interface down?)");
    int64_t window_start = c->st.cycle - s->missed_window;
    while (c->miss_len && c->misses[c->miss_head] <= window_start) {
        c->miss_head = (c->miss_head + 1) % MISS_RING;
        c->miss_len--;
    }
    if (c->miss_len >= s->max_missed)
        latch(c, F_MISSED_DEADLINES, now, "%d cycles late within %d cycles", c->miss_len, s->missed_window);
    for (int i = 0; i < c->n_nodes; i++) {
        int64_t age = now - c->heartbeat_ns[i];
        if (age > s->heartbeat_timeout_ns)
            latch(c, F_HEARTBEAT, now, "node %d: no heartbeat for %.0f ms", c->node_ids[i], age / 1e6);
        else if (c->nmt_state[i] != 5 && now > c->nmt_grace_until) {
            int ns = c->nmt_state[i];
            const char *name = ns == 0 ? "boot-up" : ns == 4 ? "stopped" : ns == 127 ? "pre-operational" : NULL;
            if (name) latch(c, F_HEARTBEAT, now, "node %d: NMT %s", c->node_ids[i], name);
            else latch(c, F_HEARTBEAT, now, "node %d: NMT %d", c->node_ids[i], ns);
        }
    }
    int grace = now <= c->nmt_grace_until; /* after a reset: a drive back to operational may not have sent yet */
    for (int j = 0; j < s->n; j++)
        if (c->st.feedback_age[j] > s->feedback_timeout && !grace)
            latch(c, F_FEEDBACK_LOST, now, "joint %d (node %d): no position for %d cycles", j + 1, s->nodes[j],
                  c->st.feedback_age[j]);
    if (s->io_node && c->st.inputs_age > s->feedback_timeout && !grace)
        latch(c, F_FEEDBACK_LOST, now, "I/O node %d: no inputs for %d cycles", s->io_node, c->st.inputs_age);
    if (s->io_node && s->io_estop_bit >= 0 && c->st.inputs_age <= s->feedback_timeout &&
        !((c->st.inputs >> s->io_estop_bit) & 1))
        latch(c, F_ESTOP, now, "e-stop pressed");
    int m = c->st.mode;
    if (m == M_HOLDING || m == M_MOVING || m == M_STOPPING) {
        for (int j = 0; j < s->n; j++) {
            if (states[j] != ST_OPERATION_ENABLED)
                latch(c, F_DRIVE_FAULT, now, "joint %d (node %d): %s", j + 1, s->nodes[j], STATE_NAMES[states[j]]);
            else if (c->st.statusword[j] & SW_FOLLOWING_ERROR)
                latch(c, F_FOLLOWING_ERROR, now, "joint %d: the drive reports its following error window exceeded",
                      j + 1);
        }
        if (c->hist_len == FEEDBACK_DELAY + 1) {
            const double *sent = c->hist[c->hist_len - FEEDBACK_DELAY];
            for (int j = 0; j < s->n; j++) {
                double err = fabs(q_actual[j] - sent[j]);
                if (c->st.feedback_age[j] == 0 && err > s->following_error) {
                    latch(c, F_FOLLOWING_ERROR, now, "joint %d: following error %.4f rad > %g", j + 1, err,
                          s->following_error);
                    break;
                }
            }
        }
    }
    if (s->host_timeout_ns > 0 && !c->closing) {
        if (c->host_calls != c->host_seen_calls) {
            c->host_seen_calls = c->host_calls;
            c->host_seen_ns = now;
        } else if (c->host_calls > 0 && now - c->host_seen_ns > s->host_timeout_ns) {
            latch(c, F_HOST_TIMEOUT, now, "host: the cell has not called in for %.0f ms (control.host_timeout %.0f ms)",
                  (now - c->host_seen_ns) / 1e6, s->host_timeout_ns / 1e6);
        }
    }
    if (c->st.mode == M_ENABLING && now > c->enable_deadline) {
        char late[200] = "";
        size_t used = 0;
        for (int j = 0; j < s->n; j++)
            if (states[j] != ST_OPERATION_ENABLED && used < sizeof late)
                used += (size_t)snprintf(late + used, sizeof late - used, "%sjoint %d: %s", used ? ", " : "", j + 1,
                                         STATE_NAMES[states[j]]);
        latch(c, F_ENABLE_TIMEOUT, now, "not enabled in time: %s", late);
    }
}

/* The setpoint guard: inside the joint ranges, a step no larger than v_max·dt, a change of step no larger than
 * a_max·dt², each against the previous two setpoints sent. 0 if q may follow, else 1 with why. */
static int guard(core *c, const double *q, char *why, size_t size) {
    int n = c->cfg.n;
    const double *prev = c->hist[c->hist_len - 1];
    const double *prev2 = c->hist_len > 1 ? c->hist[c->hist_len - 2] : prev;
    for (int j = 0; j < n; j++)
        if (!isfinite(q[j])) {
            snprintf(why, size, "not finite: joint %d", j + 1);
            return 1;
        }
    for (int j = 0; j < n; j++)
        if (q[j] < c->cfg.lower[j] - 1e-9 || q[j] > c->cfg.upper[j] + 1e-9) {
            snprintf(why, size, "joint %d at %.4f rad outside [%.4f, %.4f]", j + 1, q[j], c->cfg.lower[j],
                     c->cfg.upper[j]);
            return 1;
        }
    for (int j = 0; j < n; j++)
        if (fabs(q[j] - prev[j]) > c->max_step[j]) {
            snprintf(why, size, "joint %d step %.5f rad > %.5f (v_max·dt)", j + 1, fabs(q[j] - prev[j]),
                     c->max_step[j]);
            return 1;
        }
    for (int j = 0; j < n; j++) {
        double change = (q[j] - prev[j]) - (prev[j] - prev2[j]);
        if (fabs(change) > c->max_step_change[j]) {
            snprintf(why, size, "joint %d step change %.2e rad > %.2e (a_max·dt²)", j + 1, fabs(change),
                     c->max_step_change[j]);
            return 1;
        }
    }
    return 0;
}

static void motion_setpoint(core *c, double *q) {
    int n = c->cfg.n;
    if (c->st.mode == M_HOLDING) {
        memcpy(q, c->hold, sizeof(double) * n);
    } else if (c->st.mode == M_MOVING) {
        const double *b = c->buf[c->moving_buf];
        int len = c->buf_len[c->moving_buf];
        memcpy(q, b + (size_t)c->sample * n, sizeof(double) * n);
        c->sample++;
        if (c->sample >= len) {
            c->st.mode = M_HOLDING;
            memcpy(c->hold, q, sizeof(double) * n);
            c->moving_buf = -1;
        }
    } else {
        ramp_next(c, q);
    }
}

static void fill(int *cws, int n, int cw) {
    for (int j = 0; j < n; j++) cws[j] = cw;
}

static void setpoints(core *c, int64_t now, const int *states, const double *q_actual, int *cws, double *q) {
    int n = c->cfg.n;
    memcpy(q, q_actual, sizeof(double) * n);
    if (c->st.mode == M_ENABLING) {
        int asked = 1, enabled = 1;
        for (int j = 0; j < n; j++) {
            cws[j] = towards_enabled(states[j], c->controlwords[j]);
            asked &= c->controlwords[j] == CW_ENABLE_OPERATION;
            enabled &= states[j] == ST_OPERATION_ENABLED;
        }
        c->enabled_for = asked && enabled ? c->enabled_for + 1 : 0;
        if (c->enabled_for > FEEDBACK_DELAY) {
            c->st.mode = M_HOLDING;
            memcpy(c->hold, q_actual, sizeof(double) * n);
            memcpy(c->hist[0], q_actual, sizeof(double) * n);
            c->hist_len = 1;
        }
        return;
    }
    if (c->st.mode == M_FAULTED && c->closing && c->st.cycle >= c->disable_at) c->st.mode = M_DISABLING;
    if (c->st.mode == M_DISABLING) {
        /* Disabled: every drive reports, and none is energised (Operation Enabled, Quick Stop Active, Fault
         * Reaction Active). One that does not report cannot confirm: the disable goes on being sent (a bus back
         * from bus-off delivers it), and the host's close says which did not confirm. */
        int done = 1;
        for (int j = 0; j < n; j++)
            done &= c->st.feedback_age[j] <= c->cfg.feedback_timeout && states[j] != ST_OPERATION_ENABLED &&
                    states[j] != ST_QUICK_STOP_ACTIVE && states[j] != ST_FAULT_REACTION;
        if (done) c->st.mode = M_DISABLED;
    }
    if (c->st.mode == M_DISABLED || c->st.mode == M_DISABLING) {
        fill(cws, n, CW_DISABLE_VOLTAGE);
        return;
    }
    if (c->st.mode == M_FAULTED) {
        fill(cws, n, CW_QUICK_STOP);
        return;
    }
    motion_setpoint(c, q);
    char why[200];
    if (guard(c, q, why, sizeof why)) {
        int was_ramp = c->st.mode == M_STOPPING;
        latch(c, F_INVALID_SETPOINT, now, "%s", why);
        if (was_ramp || c->st.mode != M_STOPPING) {
            c->st.mode = M_FAULTED;
            fill(cws, n, CW_QUICK_STOP);
            memcpy(q, q_actual, sizeof(double) * n);
            return;
        }
        ramp_next(c, q);
    }
    if (c->st.mode == M_STOPPING && c->ramp_k >= c->ramp_n) c->st.mode = c->after_ramp;
    for (int j = 0; j < n; j++) cws[j] = states[j] == ST_OPERATION_ENABLED ? CW_ENABLE_OPERATION : CW_QUICK_STOP;
}

static void put_le32(uint8_t *p, int32_t v) {
    uint32_t u = (uint32_t)v;
    p[0] = u & 0xFF; p[1] = u >> 8 & 0xFF; p[2] = u >> 16 & 0xFF; p[3] = u >> 24 & 0xFF;
}

static int32_t to_counts(const core *c, int j, double q) {
    double v = nearbyint(c->cfg.offset_counts[j] + c->cfg.counts_per_rad[j] * q);
    if (v > 2147483647.0) v = 2147483647.0;
    if (v < -2147483648.0) v = -2147483648.0;
    return (int32_t)v;
}

static void run_cycle(core *c, int64_t now) {
    rt_config *s = &c->cfg;
    int n = s->n, states[MAXJ], cws[MAXJ];
    double q_actual[MAXJ], q[MAXJ];
    c->st.cycle++;
    for (int j = 0; j < n; j++)
        if (c->st.feedback_age[j] < AGE_MAX) c->st.feedback_age[j]++;
    if (c->st.inputs_age < AGE_MAX) c->st.inputs_age++;
    drain(c, now);
    for (int j = 0; j < n; j++) {
        q_actual[j] = (c->position[j] - s->offset_counts[j]) / s->counts_per_rad[j];
        states[j] = state_of(c->st.statusword[j]);
    }
    check(c, now, states, q_actual);
    setpoints(c, now, states, q_actual, cws, q);
    if (s->send_sync) {
        send_frame(c, 0x080, 0, NULL);
        c->sync_sent_ns = mono_ns();
    } else {
        c->st.bits += frame_bits(0);
    }
    for (int j = 0; j < n; j++) {
        uint8_t d[6];
        double target = states[j] == ST_OPERATION_ENABLED ? q[j] : q_actual[j];
        d[0] = cws[j] & 0xFF;
        d[1] = cws[j] >> 8 & 0xFF;
        put_le32(d + 2, to_counts(c, j, target));
        send_frame(c, 0x200 + (uint32_t)s->nodes[j], 6, d);
    }
    if (c->st.cycle % s->heartbeat_every == 0) {
        uint8_t hb = 5;
        send_frame(c, 0x700 + (uint32_t)s->master_node, 1, &hb);
    }
    if (s->io_node) {
        int byte = c->requested_outputs;
        if (byte != c->sent_outputs || now - c->sent_outputs_ns >= s->refresh_ns) {
            uint8_t b = (uint8_t)byte;
            if (send_frame(c, 0x200 + (uint32_t)s->io_node, 1, &b)) {
                c->sent_outputs = byte;
                c->sent_outputs_ns = now;
            }
        }
    }
    flush_tx(c);
    memcpy(c->controlwords, cws, sizeof cws);
    if (c->hist_len == FEEDBACK_DELAY + 1) {
        memmove(c->hist[0], c->hist[1], sizeof(double) * MAXJ * FEEDBACK_DELAY);
        c->hist_len--;
    }
    memcpy(c->hist[c->hist_len++], q, sizeof(double) * n);
    memcpy(c->st.q_command, q, sizeof(double) * n);
    memcpy(c->st.q_actual, q_actual, sizeof(double) * n);
    c->st.outputs = c->requested_outputs;
}

static void take_pending(core *c) {
    if (c->pending && (c->st.mode == M_HOLDING || c->st.mode == M_MOVING)) {
        c->active = 1 - c->active;
        c->moving_buf = c->active;
        c->sample = 0;
        c->st.mode = M_MOVING;
    }
    c->pending = 0;
}

static void record(core *c, int64_t due, int64_t begin, int64_t end, int64_t skipped) {
    int64_t i = c->st.count % TIMING_RING;
    c->t_due[i] = due; c->t_start[i] = begin; c->t_end[i] = end;
    c->st.count++;
    if (skipped || end > due + c->cfg.deadline_ns) {
        for (int64_t k = 0; k < 1 + skipped && k < MISS_RING; k++) {
            c->misses[(c->miss_head + c->miss_len) % MISS_RING] = c->st.cycle;
            if (c->miss_len < MISS_RING) c->miss_len++;
            else c->miss_head = (c->miss_head + 1) % MISS_RING;
        }
        c->st.missed += 1 + skipped;
    }
}

static void tick(core *c, int64_t due, int64_t begin, int64_t skipped) {
    c->send_by = begin + c->cfg.deadline_ns;
    take_pending(c);
    run_cycle(c, begin);
    record(c, due, begin, mono_ns(), skipped);
}

/* ---- the thread ---------------------------------------------------------------------------------------- */

#define STACK_PREFAULT (64 * 1024)

/* The stack the cycle will use, touched once before the first cycle: no page fault in the loop. */
static void __attribute__((noinline)) prefault_stack(void) {
    volatile char stack[STACK_PREFAULT];
    for (size_t i = 0; i < sizeof stack; i += 4096) stack[i] = 0;
}

static void *thread_main(void *arg) {
    core *c = arg;
    int64_t period = c->cfg.period_ns;
    prefault_stack();
    int64_t next = mono_ns() + period;
    while (!__atomic_load_n(&c->stop, __ATOMIC_ACQUIRE)) {
        sleep_until(next);
        int64_t now = mono_ns(), skipped = 0;
        if (now >= next + period) skipped = (now - next) / period;
        int64_t due = next + skipped * period;
        int64_t stall = __atomic_load_n(&c->stall_ns, __ATOMIC_RELAXED);
        if (stall) sleep_until(mono_ns() + stall); /* fault injection, outside the lock */
        pthread_mutex_lock(&c->mu);
        c->sync_sent_ns = now;
        tick(c, due, now, skipped);
        int64_t sync_at = c->sync_sent_ns;
        pthread_mutex_unlock(&c->mu);
        /* Never early: a cycle woken late (beyond the timer's own jitter, a twentieth of the period) moves the
         * schedule, so the next SYNC is a whole period after this one rather than a short interval later. */
        next = due + period;
        if (next < sync_at + period - period / 20) next = sync_at + period;
    }
    pthread_mutex_lock(&c->mu);
    c->st.died = 1; /* the thread has ended: the host's died() says so unless it closed the core */
    pthread_mutex_unlock(&c->mu);
    return NULL;
}

/* ---- the API (ctypes) ---------------------------------------------------------------------------------- */

const char *rt_source_sha256(void) { return RTCORE_SOURCE_SHA256; }
const char *rt_mode_name(int i) { return i >= 0 && i < M_COUNT ? MODE_NAMES[i] : NULL; }
const char *rt_fault_name(int i) { return i >= 0 && i < F_COUNT ? FAULT_NAMES[i] : NULL; }
const char *rt_play_name(int i) { return i >= 0 && i < PLAY_COUNT ? PLAY_NAMES[i] : NULL; }
int rt_sizeof_config(void) { return (int)sizeof(rt_config); }
int rt_sizeof_status(void) { return (int)sizeof(rt_status); }

/* 0 if the core can run on cfg, else 1 and why (a zero period or timeout, a bit outside the I/O byte, ...). */
int rt_check_config(const rt_config *cfg, char *why, int size) {
#define BAD(...) do { snprintf(why, (size_t)size, __VA_ARGS__); return 1; } while (0)
    if (cfg->n < 1 || cfg->n > MAXJ) BAD("%d joints (1..%d)", cfg->n, MAXJ);
    if (cfg->period_ns <= 0) BAD("period %lld ns: must be positive", (long long)cfg->period_ns);
    if (cfg->deadline_ns <= 0 || cfg->deadline_ns > cfg->period_ns)
        BAD("deadline %lld ns: must be positive and at most the period", (long long)cfg->deadline_ns);
    if (cfg->heartbeat_timeout_ns <= 0) BAD("heartbeat timeout %lld ns: must be positive",
                                            (long long)cfg->heartbeat_timeout_ns);
    if (cfg->enable_timeout_ns <= 0) BAD("enable timeout %lld ns: must be positive", (long long)cfg->enable_timeout_ns);
    if (cfg->refresh_ns <= 0) BAD("output refresh %lld ns: must be positive", (long long)cfg->refresh_ns);
    if (cfg->nmt_grace_ns < 0) BAD("NMT grace %lld ns: must not be negative", (long long)cfg->nmt_grace_ns);
    if (cfg->host_timeout_ns < 0) BAD("host timeout %lld ns: must not be negative", (long long)cfg->host_timeout_ns);
    if (cfg->heartbeat_every < 1) BAD("heartbeat every %d cycles: at least 1", cfg->heartbeat_every);
    if (cfg->feedback_timeout < 1) BAD("feedback timeout %d cycles: at least 1", cfg->feedback_timeout);
    if (cfg->max_missed < 1 || cfg->missed_window < 1) BAD("missed deadlines %d in %d cycles: both at least 1",
                                                           cfg->max_missed, cfg->missed_window);
    if (cfg->capacity < 2) BAD("a trajectory of %d samples: at least 2", cfg->capacity);
    if (cfg->n_warnings < 0 || cfg->n_warnings > MAXWARN) BAD("%d EMCY warnings (0..%d)", cfg->n_warnings, MAXWARN);
    if (cfg->io_estop_bit < -1 || cfg->io_estop_bit > 7) BAD("e-stop input bit %d (0..7, -1 not fitted)",
                                                            cfg->io_estop_bit);
    if (cfg->safe_clear & ~0xFF) BAD("safe outputs 0x%X beyond the 8-bit I/O byte", (unsigned)cfg->safe_clear);
    if (cfg->priority < 0 || cfg->priority > 99) BAD("SCHED_FIFO priority %d (0..99)", cfg->priority);
    if (cfg->master_node < 1 || cfg->master_node > 127) BAD("master node %d (1..127)", cfg->master_node);
    if (cfg->io_node < 0 || cfg->io_node > 127) BAD("I/O node %d (1..127, 0 none)", cfg->io_node);
    if (!(cfg->following_error > 0 && isfinite(cfg->following_error)))
        BAD("following error %g rad: must be positive", cfg->following_error);
    for (int j = 0; j < cfg->n; j++) {
        if (cfg->nodes[j] < 1 || cfg->nodes[j] > 127) BAD("joint %d: node %d (1..127)", j + 1, cfg->nodes[j]);
        if (!(isfinite(cfg->counts_per_rad[j]) && cfg->counts_per_rad[j] != 0) || !isfinite(cfg->offset_counts[j]))
            BAD("joint %d: %g counts per rad, offset %g", j + 1, cfg->counts_per_rad[j], cfg->offset_counts[j]);
        if (!(cfg->velocity[j] > 0 && isfinite(cfg->velocity[j])) ||
            !(cfg->acceleration[j] > 0 && isfinite(cfg->acceleration[j])))
            BAD("joint %d: velocity %g, acceleration %g: both must be positive", j + 1, cfg->velocity[j],
                cfg->acceleration[j]);
        if (!(cfg->lower[j] < cfg->upper[j]) || !isfinite(cfg->lower[j]) || !isfinite(cfg->upper[j]))
            BAD("joint %d: range [%g, %g]", j + 1, cfg->lower[j], cfg->upper[j]);
    }
#undef BAD
    return 0;
}

/* A core on its own duplicate of fd (the caller's may close whenever it likes); NULL for a configuration that
 * rt_check_config refuses, a descriptor that cannot be duplicated, or no memory. */
void *rt_create(const rt_config *cfg, int fd) {
    char why[200];
    if (rt_check_config(cfg, why, sizeof why)) return NULL;
    core *c = calloc(1, sizeof(core));
    if (!c) return NULL;
    c->cfg = *cfg;
    c->fd = fcntl(fd, F_DUPFD_CLOEXEC, 0);
    if (c->fd < 0) {
        free(c);
        return NULL;
    }
    int domain = 0;
    socklen_t len = sizeof domain;
    /* On a CAN_RAW socket (the line) the twin's fault injection never runs. */
    c->injectable = getsockopt(c->fd, SOL_SOCKET, SO_DOMAIN, &domain, &len) == 0 && domain != AF_CAN;
    int on = 1;
    c->stamped = setsockopt(c->fd, SOL_SOCKET, SO_TIMESTAMPNS, &on, sizeof on) == 0;
    for (int k = 0; k < 2; k++) {
        c->buf[k] = calloc((size_t)cfg->capacity * cfg->n, sizeof(double));
        if (!c->buf[k]) {
            free(c->buf[0]);
            close(c->fd);
            free(c);
            return NULL;
        }
    }
    pthread_mutexattr_t ma;
    pthread_mutexattr_init(&ma);
    pthread_mutexattr_setprotocol(&ma, PTHREAD_PRIO_INHERIT);
    pthread_mutex_init(&c->mu, &ma);
    pthread_mutexattr_destroy(&ma);
    pthread_condattr_t ca;
    pthread_condattr_init(&ca);
    pthread_condattr_setclock(&ca, CLOCK_MONOTONIC);
    pthread_cond_init(&c->rx_cond, &ca);
    pthread_condattr_destroy(&ca);
    for (int j = 0; j < cfg->n; j++) {
        double period = cfg->period_ns * 1e-9;
        c->node_ids[c->n_nodes++] = cfg->nodes[j];
        c->max_step[j] = cfg->velocity[j] * period * (1 + TOLERANCE);
        c->max_step_change[j] = cfg->acceleration[j] * period * period * (1 + TOLERANCE);
        c->controlwords[j] = CW_DISABLE_VOLTAGE;
    }
    if (cfg->io_node) c->node_ids[c->n_nodes++] = cfg->io_node;
    for (int i = 0; i < c->n_nodes; i++) c->nmt_state[i] = 5;
    c->moving_buf = -1;
    c->sent_outputs = -1;
    c->st.mode = M_DISABLED;
    return c;
}

/* Where the boot left every drive (statusword, position in counts) and the inputs; the heartbeats count from
 * now_ns. */
void rt_seed(void *h, const int32_t *statusword, const int32_t *position, int32_t inputs, int64_t now_ns) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    for (int j = 0; j < c->cfg.n; j++) {
        c->st.statusword[j] = statusword[j];
        c->position[j] = position[j];
        c->st.q_actual[j] = c->st.q_command[j] = (position[j] - c->cfg.offset_counts[j]) / c->cfg.counts_per_rad[j];
    }
    c->st.inputs = inputs;
    for (int i = 0; i < c->n_nodes; i++) {
        c->heartbeat_ns[i] = now_ns;
        c->nmt_state[i] = 5;
    }
    c->emcy_len = 0; /* the boot's frames are the boot's: canopen took them */
    c->bus_error = 0;
    c->seeded = 1;
    pthread_mutex_unlock(&c->mu);
}

/* The cyclic thread: 1 with SCHED_FIFO granted, 0 at normal priority, -1 if it could not start. */
int rt_start(void *h) {
    core *c = h;
    if (c->thread_on || c->closed) return -1;
    /* Every page the process has and will have stays in memory once touched (ONFAULT: nothing populated up
     * front, which would pin every mapping torch reserves): no major fault on the cycle's path. */
#ifdef MCL_ONFAULT
    int locked = mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT);
#else
    int locked = mlockall(MCL_CURRENT | MCL_FUTURE);
#endif
    int lock_errno = locked == 0 ? 0 : errno;
    mlock(c, sizeof *c);
    for (int k = 0; k < 2; k++) mlock(c->buf[k], (size_t)c->cfg.capacity * c->cfg.n * sizeof(double));
    pthread_attr_t a;
    pthread_attr_init(&a);
    int granted = 0;
    if (c->cfg.priority > 0) {
        struct sched_param sp = {.sched_priority = c->cfg.priority};
        pthread_attr_setinheritsched(&a, PTHREAD_EXPLICIT_SCHED);
        pthread_attr_setschedpolicy(&a, SCHED_FIFO);
        pthread_attr_setschedparam(&a, &sp);
        granted = 1;
    }
    __atomic_store_n(&c->stop, 0, __ATOMIC_RELEASE);
    /* thread_on before the thread exists: from here on the caller's thread never steps or reads the descriptor;
     * the lock held until it is set, so the thread's first cycle sees a consistent core. */
    pthread_mutex_lock(&c->mu);
    c->st.mem_locked = lock_errno ? -lock_errno : 1;
    int64_t now = mono_ns();
    for (int i = 0; i < c->n_nodes; i++)
        if (c->heartbeat_ns[i] < now) c->heartbeat_ns[i] = now;
    c->thread_on = 1;
    int r = pthread_create(&c->thread, &a, thread_main, c);
    if (r != 0 && granted) { /* SCHED_FIFO refused: the same thread at normal priority */
        pthread_attr_destroy(&a);
        pthread_attr_init(&a);
        granted = 0;
        r = pthread_create(&c->thread, &a, thread_main, c);
    }
    pthread_attr_destroy(&a);
    if (r != 0) {
        c->thread_on = 0;
        pthread_mutex_unlock(&c->mu);
        return -1;
    }
    pthread_setname_np(c->thread, "rt-core");
    pthread_mutex_unlock(&c->mu);
    return granted;
}

/* The thread ended (if it runs) and the descriptor let go: every later call leaves it alone. Once. */
void rt_close(void *h) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    int was_on = c->thread_on, was_closed = c->closed;
    c->closed = 1;
    __atomic_store_n(&c->stop, 1, __ATOMIC_RELEASE);
    pthread_cond_broadcast(&c->rx_cond);
    pthread_mutex_unlock(&c->mu);
    if (was_closed) return;
    if (was_on) pthread_join(c->thread, NULL);
    pthread_mutex_lock(&c->mu);
    c->thread_on = 0;
    close(c->fd);
    pthread_mutex_unlock(&c->mu);
}

void rt_destroy(void *h) {
    core *c = h;
    if (!c) return;
    rt_close(c);
    munlock(c, sizeof *c);
    pthread_mutex_destroy(&c->mu);
    pthread_cond_destroy(&c->rx_cond);
    free(c->buf[0]);
    free(c->buf[1]);
    free(c);
}

/* One cycle now, in the caller's thread: lockstep on a simulated clock (never beside rt_start). */
int rt_step(void *h, int64_t now_ns) {
    core *c = h;
    if (c->thread_on || c->closed) return -1;
    pthread_mutex_lock(&c->mu);
    c->send_by = mono_ns() + c->cfg.deadline_ns;
    take_pending(c);
    run_cycle(c, now_ns);
    record(c, now_ns, now_ns, now_ns + c->stall_ns, 0); /* a stall injected is simulated time, not slept */
    pthread_mutex_unlock(&c->mu);
    return 0;
}

void rt_status_of(void *h, rt_status *out) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    *out = c->st;
    pthread_mutex_unlock(&c->mu);
}

/* Commands, taken between cycles. */
void rt_enable(void *h, int64_t now_ns) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    if (c->st.mode == M_DISABLED && c->st.fault_kind == F_NONE) { /* a latched fault wants reset() */
        c->closing = 0;
        c->st.mode = M_ENABLING;
        c->enabled_for = 0;
        c->enable_deadline = now_ns + c->cfg.enable_timeout_ns;
    }
    pthread_mutex_unlock(&c->mu);
}

/* A trajectory sampled at the period from its t = 0 (the last sample where it ends): played from the next
 * cycle, in place of whatever plays (or was handed in and not yet taken: the later play wins, as on the Python
 * loop). PLAY_TAKEN, PLAY_REFUSED (the mode takes no motion) or PLAY_TOO_LONG. */
int rt_play(void *h, const double *q, int samples) {
    core *c = h;
    if (samples < 1 || samples > c->cfg.capacity) return PLAY_TOO_LONG;
    pthread_mutex_lock(&c->mu);
    int mode = c->st.mode, k = 1 - c->active;
    c->pending = 0; /* a play not yet taken is given up: the other buffer is no cycle's until pending says so */
    pthread_mutex_unlock(&c->mu);
    if (mode != M_HOLDING && mode != M_MOVING) return PLAY_REFUSED;
    memcpy(c->buf[k], q, sizeof(double) * (size_t)samples * c->cfg.n); /* without the lock: see above */
    pthread_mutex_lock(&c->mu);
    c->buf_len[k] = samples;
    c->pending = 1;
    pthread_mutex_unlock(&c->mu);
    return PLAY_TAKEN;
}

void rt_set_outputs(void *h, int32_t byte) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    if (c->st.fault_kind == F_NONE) c->requested_outputs = byte;
    pthread_mutex_unlock(&c->mu);
}

void rt_request_stop(void *h, const char *reason, int64_t now_ns) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    latch(c, F_STOP_REQUEST, now_ns, "%s", reason);
    pthread_mutex_unlock(&c->mu);
}

/* Clear a latched fault and re-enable; a cause still present latches again at once (a silent node within its
 * timeout). 1 if it was faulted. */
int rt_reset(void *h, int64_t now_ns) {
    core *c = h;
    int was = 0;
    pthread_mutex_lock(&c->mu);
    if (c->st.mode == M_FAULTED || (c->st.mode == M_DISABLED && c->st.fault_kind != F_NONE)) {
        was = 1;
        c->st.fault_kind = F_NONE;
        c->st.also = 0;
        c->st.fault_msg[0] = 0;
        c->bus_error = 0;
        c->miss_len = 0;
        c->st.mode = M_ENABLING;
        c->enabled_for = 0;
        c->enable_deadline = now_ns + c->cfg.enable_timeout_ns;
        /* Each node's next heartbeat tells: one whose communication was reset is pre-operational until the
         * NMT start that comes with a reset. */
        for (int i = 0; i < c->n_nodes; i++) {
            c->nmt_state[i] = 5;
            c->heartbeat_ns[i] = now_ns;
        }
        for (int j = 0; j < c->cfg.n; j++) c->st.feedback_age[j] = 0;
        c->st.inputs_age = 0;
        c->nmt_grace_until = now_ns + c->cfg.nmt_grace_ns;
        c->host_seen_ns = now_ns;
        c->closing = 0;
    }
    pthread_mutex_unlock(&c->mu);
    return was;
}

/* Bring the arm to rest and disable every drive; carried out whatever latches meanwhile (the host, which asks
 * this as it closes, is no longer watched). */
void rt_disable(void *h) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    c->closing = 1;
    int m = c->st.mode;
    if (m == M_HOLDING || m == M_MOVING) begin_ramp(c, M_DISABLING);
    else if (m == M_STOPPING) c->after_ramp = M_DISABLING;
    else if (m == M_ENABLING || m == M_DISABLED) c->st.mode = M_DISABLING;
    /* M_FAULTED: on to disabling once any stop the drives make themselves has had its time (setpoints()) */
    pthread_mutex_unlock(&c->mu);
}

/* The host's call each step of the cell: its silence past host_timeout, once it has called, is a fault. */
void rt_host_alive(void *h) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    c->host_calls++;
    pthread_mutex_unlock(&c->mu);
}

/* Fault injection for the twin (refused on a CAN_RAW socket, the line): every cycle's frames leave ns late. */
int rt_inject_stall(void *h, int64_t ns) {
    core *c = h;
    if (!c->injectable) return -1;
    __atomic_store_n(&c->stall_ns, ns, __ATOMIC_RELAXED);
    return 0;
}

/* Fault injection for the twin: the next n sends find the transmit queue full (n < 0: every one). */
int rt_inject_busy(void *h, int n) {
    core *c = h;
    if (!c->injectable) return -1;
    pthread_mutex_lock(&c->mu);
    c->busy_inject = n;
    pthread_mutex_unlock(&c->mu);
    return 0;
}

/* ---- pass-through: non-cyclic frames (SDO, NMT) for python-can, one owner of the descriptor ------------- */

/* Queue a frame to send: it leaves after a cycle's own frames, PASS_PER_CYCLE a cycle. Before rt_seed (the boot,
 * no cycle yet) it leaves at once. 0 sent or queued, -1 queue full or refused. */
int rt_send(void *h, uint32_t id, int dlc, const uint8_t *data) {
    core *c = h;
    struct frame f;
    memset(&f, 0, sizeof f);
    f.id = id;
    f.dlc = (uint8_t)(dlc > 8 ? 8 : dlc);
    memcpy(f.data, data, f.dlc);
    int r = 0;
    pthread_mutex_lock(&c->mu);
    if (c->closed) {
        r = -1;
    } else if (!c->thread_on && !c->seeded) {
        if (send(c->fd, &f, sizeof f, MSG_DONTWAIT | MSG_NOSIGNAL) != (ssize_t)sizeof f) r = -1;
        else c->st.bits += frame_bits(f.dlc);
    } else if (c->tx_len < RING) {
        c->tx[(c->tx_head + c->tx_len++) % RING] = f;
    } else {
        r = -1;
    }
    pthread_mutex_unlock(&c->mu);
    return r;
}

/* The next pass-through frame within timeout_ns (0: only what is there): 1 and the frame, or 0. Without the
 * thread, the caller's thread reads the descriptor itself. */
int rt_recv(void *h, struct frame *out, int64_t *stamp_ns, int64_t timeout_ns) {
    core *c = h;
    int64_t end = mono_ns() + (timeout_ns > 0 ? timeout_ns : 0);
    pthread_mutex_lock(&c->mu);
    for (;;) {
        if (c->closed) break;
        if (c->rx_len) {
            *out = c->rx[c->rx_head];
            *stamp_ns = c->rx_ns[c->rx_head];
            c->rx_head = (c->rx_head + 1) % RING;
            c->rx_len--;
            pthread_mutex_unlock(&c->mu);
            return 1;
        }
        int64_t left = end - mono_ns();
        if (!c->thread_on) {
            drain(c, mono_ns());
            if (c->rx_len) continue;
            if (left <= 0) break;
            pthread_mutex_unlock(&c->mu);
            struct pollfd p = {.fd = c->fd, .events = POLLIN};
            int ms = (int)((left + 999999) / 1000000);
            poll(&p, 1, ms > 10 ? 10 : ms);
            pthread_mutex_lock(&c->mu);
            continue;
        }
        if (left <= 0) break;
        struct timespec ts = {.tv_sec = end / 1000000000LL, .tv_nsec = end % 1000000000LL};
        pthread_cond_timedwait(&c->rx_cond, &c->mu, &ts);
    }
    pthread_mutex_unlock(&c->mu);
    return 0;
}

/* EMCY since the last call (for the log): how many were copied. */
int rt_emcy_take(void *h, rt_emcy *out, int max) {
    core *c = h;
    int k = 0;
    pthread_mutex_lock(&c->mu);
    while (c->emcy_len && k < max) {
        out[k++] = c->emcy[c->emcy_head];
        c->emcy_head = (c->emcy_head + 1) % EMCY_RING;
        c->emcy_len--;
    }
    pthread_mutex_unlock(&c->mu);
    return k;
}

/* Cycles first..stop-1 (counted from 0) as far as the ring holds them: due, start, end (ns). Copied a chunk
 * at a time, so the cycle never waits long for the lock. */
int rt_timing(void *h, int64_t first, int64_t stop, int64_t *due, int64_t *start, int64_t *end) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    if (first < c->st.count - TIMING_RING) first = c->st.count - TIMING_RING;
    if (first < 0) first = 0;
    if (stop > c->st.count) stop = c->st.count;
    pthread_mutex_unlock(&c->mu);
    int k = 0;
    for (int64_t i = first; i < stop;) {
        pthread_mutex_lock(&c->mu);
        for (int n = 0; n < 1024 && i < stop; n++, i++, k++) {
            int64_t r = i % TIMING_RING;
            due[k] = c->t_due[r]; start[k] = c->t_start[r]; end[k] = c->t_end[r];
        }
        pthread_mutex_unlock(&c->mu);
    }
    return k;
}

void rt_reset_load(void *h) {
    core *c = h;
    pthread_mutex_lock(&c->mu);
    c->st.bits = 0;
    pthread_mutex_unlock(&c->mu);
}

/* ---- what this machine gives any thread: the bench's floor ---------------------------------------------- */

typedef struct { int64_t period_ns; int n; int64_t *late; } probe_args;

static void *probe_main(void *arg) {
    probe_args *p = arg;
    int64_t next = mono_ns() + p->period_ns;
    for (int i = 0; i < p->n; i++) {
        sleep_until(next);
        p->late[i] = mono_ns() - next;
        next += p->period_ns;
    }
    return NULL;
}

/* n absolute-time sleeps of period_ns on a thread at SCHED_FIFO `priority` (0: normal), doing nothing else:
 * how late each woke (ns). 1 with SCHED_FIFO, 0 without, -1 if no thread started. */
int rt_probe_wake(int64_t period_ns, int n, int priority, int64_t *late) {
    probe_args p = {.period_ns = period_ns, .n = n, .late = late};
    pthread_t t;
    pthread_attr_t a;
    pthread_attr_init(&a);
    int granted = 0;
    if (priority > 0) {
        struct sched_param sp = {.sched_priority = priority};
        pthread_attr_setinheritsched(&a, PTHREAD_EXPLICIT_SCHED);
        pthread_attr_setschedpolicy(&a, SCHED_FIFO);
        pthread_attr_setschedparam(&a, &sp);
        granted = 1;
    }
    int r = pthread_create(&t, &a, probe_main, &p);
    if (r != 0 && granted) {
        pthread_attr_destroy(&a);
        pthread_attr_init(&a);
        granted = 0;
        r = pthread_create(&t, &a, probe_main, &p);
    }
    pthread_attr_destroy(&a);
    if (r != 0) return -1;
    pthread_join(t, NULL);
    return granted;
}
