/*
 * fake_hd.c - a stand-in for the OpenHaptics HD library at its C boundary.
 *
 * Exports the HD calls drivers/haptic.py makes, with the HD types and
 * constant values (OpenHaptics 3.x hdDefines.h / hdScheduler.h), so the
 * driver loads it through the same ctypes path as libHD.so:
 *
 *   hdInitDevice, hdDisableDevice, hdMakeCurrentDevice, hdEnable, hdDisable,
 *   hdStartScheduler, hdStopScheduler, hdScheduleAsynchronous, hdUnschedule,
 *   hdBeginFrame, hdEndFrame, hdGetDoublev, hdGetIntegerv, hdSetDoublev,
 *   hdGetError, hdGetErrorString.
 *
 * hdStartScheduler starts a thread that calls every scheduled callback at
 * ~1 kHz (absolute-deadline sleeps) until it returns HD_CALLBACK_DONE or the
 * scheduler stops. The stylus follows a scripted motion
 * p(t) = p0 + a * sin(2 pi f t) per axis (fake_hd_script). Every force set
 * with hdSetDoublev(HD_CURRENT_FORCE) is recorded (last value, count, the
 * largest norm, non-finite values seen). Frame misuse (Get/Set outside
 * Begin/End) raises HD_ILLEGAL_BEGIN/END like the real library;
 * fake_hd_inject_error makes the next hdEndFrame report an error.
 *
 * Test-only calls: fake_hd_script, fake_hd_set_position, fake_hd_set_buttons,
 * fake_hd_force, fake_hd_stats, fake_hd_inject_error, fake_hd_fail_init,
 * fake_hd_square, fake_hd_set_realtime, fake_hd_set_spin, fake_hd_realtime,
 * fake_hd_log_start, fake_hd_log_read, fake_hd_log_stop.
 *
 * fake_hd_square(a, b, half_period_s): the stylus jumps between a and b every
 * half period (by this library's clock; for step-response latencies).
 * fake_hd_set_realtime(prio): the next hdStartScheduler runs its thread
 * SCHED_FIFO at prio (as the real scheduler runs) when the process may;
 * fake_hd_realtime() says whether it does (1), does not (0), or has not
 * started (-1).  fake_hd_set_spin(s): the scheduler sleeps until s
 * (0 <= s < 1 ms) before each tick and busy-waits the rest (0: sleeps the
 * whole period), like a scheduler paced by the device rather than by an
 * idle CPU's wake-up.  fake_hd_log_start(capacity): every scheduler tick from now
 * on (up to capacity) is logged by the scheduler thread as FAKE_HD_LOG_FIELDS
 * doubles: tick start, tick end (after the callbacks), the last position
 * read's time and value (3), the last force set's time and value (3), the
 * number of force sets in the tick; fake_hd_log_read copies them out.
 *
 * Build: cc -shared -fPIC -O2 -pthread -o libfakehd.so fake_hd.c -lm
 */
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef unsigned int HHD;
typedef unsigned int HDenum;
typedef unsigned int HDerror;
typedef unsigned int HDCallbackCode;
typedef unsigned long HDSchedulerHandle;
typedef unsigned short HDushort;
typedef int HDint;
typedef double HDdouble;
typedef const char *HDstring;
typedef HDCallbackCode (*HDSchedulerCallback)(void *pUserData);

typedef struct {
    HDerror errorCode;
    int internalErrorCode;
    HHD hHD;
} HDErrorInfo;

#define HD_SUCCESS 0x0000
#define HD_INVALID_ENUM 0x0100
#define HD_INVALID_OPERATION 0x0102
#define HD_BAD_HANDLE 0x0104
#define HD_DEVICE_ALREADY_INITIATED 0x0301
#define HD_COMM_ERROR 0x0302
#define HD_SCHEDULER_FULL 0x0501
#define HD_ILLEGAL_BEGIN 0x0400
#define HD_ILLEGAL_END 0x0401
#define HD_CURRENT_BUTTONS 0x2000
#define HD_CURRENT_POSITION 0x2050
#define HD_CURRENT_FORCE 0x2700
#define HD_FORCE_OUTPUT 0x4000
#define HD_INVALID_HANDLE 0xFFFFFFFF
#define HD_CALLBACK_DONE 0
#define HD_CALLBACK_CONTINUE 1

#define MAX_CALLBACKS 8
#define DEVICE_HANDLE 1u

static pthread_mutex_t g_mu = PTHREAD_MUTEX_INITIALIZER;
static pthread_t g_thread;
static int g_thread_running = 0;
static volatile int g_stop = 0;

static int g_initialized = 0;
static int g_fail_init = 0;
static int g_force_enabled = 0;
static int g_in_frame = 0;
static HDerror g_error = HD_SUCCESS;
static HDerror g_inject = HD_SUCCESS;

static HDSchedulerCallback g_cb[MAX_CALLBACKS];
static void *g_cb_data[MAX_CALLBACKS];

/* scripted stylus motion, device frame [mm] */
static double g_p0[3], g_amp[3], g_freq_hz[3];
static int g_buttons = 0;
static double g_t0 = 0.0;

/* square-wave stylus (fake_hd_square) */
static int g_square = 0;
static double g_sq_a[3], g_sq_b[3], g_sq_half_s = 1.0;

/* real-time scheduler thread (fake_hd_set_realtime) */
static int g_rt_prio = 0;
static _Atomic long g_spin_ns = 0;   /* fake_hd_set_spin */
static volatile int g_rt_state = -1;

/* per-tick log (fake_hd_log_start), written by the scheduler thread */
#define FAKE_HD_LOG_FIELDS 12
static double *g_log = NULL;
static long g_log_cap = 0;
static atomic_long g_log_n = 0;
static double g_tick_pos_t, g_tick_pos[3], g_tick_force_t, g_tick_force[3];
static int g_tick_force_sets = 0;

/* recorded forces */
static double g_force[3];
static uint64_t g_force_count = 0, g_ticks = 0, g_nonfinite = 0;
static double g_force_max_norm = 0.0;

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void set_error(HDerror e) {
    if (g_error == HD_SUCCESS) g_error = e;
}

/* ------------------------------------------------------------ device */

HHD hdInitDevice(HDstring name) {
    (void)name;
    pthread_mutex_lock(&g_mu);
    HHD h = DEVICE_HANDLE;
    if (g_fail_init) {
        set_error(HD_COMM_ERROR);
        h = HD_INVALID_HANDLE;
    } else if (g_initialized) {
        set_error(HD_DEVICE_ALREADY_INITIATED);
        h = HD_INVALID_HANDLE;
    } else {
        g_initialized = 1;
        g_t0 = now_s();
    }
    pthread_mutex_unlock(&g_mu);
    return h;
}

void hdDisableDevice(HHD h) {
    pthread_mutex_lock(&g_mu);
    if (h != DEVICE_HANDLE || !g_initialized) set_error(HD_BAD_HANDLE);
    g_initialized = 0;
    g_force_enabled = 0;
    pthread_mutex_unlock(&g_mu);
}

void hdMakeCurrentDevice(HHD h) {
    if (h != DEVICE_HANDLE) set_error(HD_BAD_HANDLE);
}

void hdEnable(HDenum cap) {
    if (cap == HD_FORCE_OUTPUT) g_force_enabled = 1; else set_error(HD_INVALID_ENUM);
}

void hdDisable(HDenum cap) {
    if (cap == HD_FORCE_OUTPUT) g_force_enabled = 0; else set_error(HD_INVALID_ENUM);
}

/* ------------------------------------------------------------ frames and state */

void hdBeginFrame(HHD h) {
    if (h != DEVICE_HANDLE || !g_initialized) { set_error(HD_BAD_HANDLE); return; }
    if (g_in_frame) { set_error(HD_ILLEGAL_BEGIN); return; }
    g_in_frame = 1;
}

void hdEndFrame(HHD h) {
    if (h != DEVICE_HANDLE) { set_error(HD_BAD_HANDLE); return; }
    if (!g_in_frame) { set_error(HD_ILLEGAL_END); return; }
    g_in_frame = 0;
    pthread_mutex_lock(&g_mu);
    if (g_inject != HD_SUCCESS) { set_error(g_inject); g_inject = HD_SUCCESS; }
    pthread_mutex_unlock(&g_mu);
}

void hdGetDoublev(HDenum what, HDdouble *v) {
    if (!g_in_frame) { set_error(HD_ILLEGAL_BEGIN); return; }
    if (what == HD_CURRENT_POSITION) {
        pthread_mutex_lock(&g_mu);
        double now = now_s(), t = now - g_t0;
        if (g_square) {
            const double *p = ((long)floor(t / g_sq_half_s)) % 2 ? g_sq_b : g_sq_a;
            for (int i = 0; i < 3; i++) v[i] = p[i];
        } else {
            for (int i = 0; i < 3; i++)
                v[i] = g_p0[i] + g_amp[i] * sin(2.0 * M_PI * g_freq_hz[i] * t);
        }
        g_tick_pos_t = now;
        memcpy(g_tick_pos, v, sizeof g_tick_pos);
        pthread_mutex_unlock(&g_mu);
    } else {
        set_error(HD_INVALID_ENUM);
    }
}

void hdGetIntegerv(HDenum what, HDint *v) {
    if (!g_in_frame) { set_error(HD_ILLEGAL_BEGIN); return; }
    if (what == HD_CURRENT_BUTTONS) v[0] = g_buttons; else set_error(HD_INVALID_ENUM);
}

void hdSetDoublev(HDenum what, const HDdouble *v) {
    if (!g_in_frame) { set_error(HD_ILLEGAL_BEGIN); return; }
    if (what != HD_CURRENT_FORCE) { set_error(HD_INVALID_ENUM); return; }
    pthread_mutex_lock(&g_mu);
    int finite = isfinite(v[0]) && isfinite(v[1]) && isfinite(v[2]);
    if (!finite) g_nonfinite++;
    g_tick_force_t = now_s();
    memcpy(g_tick_force, v, sizeof g_tick_force);
    g_tick_force_sets++;
    if (g_force_enabled && finite) {
        double n = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
        memcpy(g_force, v, sizeof g_force);
        if (n > g_force_max_norm) g_force_max_norm = n;
    }
    g_force_count++;
    pthread_mutex_unlock(&g_mu);
}

HDErrorInfo hdGetError(void) {
    HDErrorInfo e;
    e.errorCode = g_error;
    e.internalErrorCode = g_error ? 42 : 0;
    e.hHD = DEVICE_HANDLE;
    g_error = HD_SUCCESS;
    return e;
}

HDstring hdGetErrorString(HDerror code) {
    switch (code) {
    case HD_SUCCESS: return "HD_SUCCESS";
    case HD_COMM_ERROR: return "HD_COMM_ERROR";
    case HD_DEVICE_ALREADY_INITIATED: return "HD_DEVICE_ALREADY_INITIATED";
    case HD_ILLEGAL_BEGIN: return "HD_ILLEGAL_BEGIN";
    case HD_ILLEGAL_END: return "HD_ILLEGAL_END";
    default: return "fake HD error";
    }
}

/* ------------------------------------------------------------ scheduler */

static void log_tick(double t_start) {
    long n = atomic_load_explicit(&g_log_n, memory_order_relaxed);
    if (g_log == NULL || n >= g_log_cap) return;
    double *e = g_log + n * FAKE_HD_LOG_FIELDS;
    pthread_mutex_lock(&g_mu);
    e[0] = t_start;
    e[1] = now_s();
    e[2] = g_tick_pos_t;
    memcpy(e + 3, g_tick_pos, sizeof g_tick_pos);
    e[6] = g_tick_force_t;
    memcpy(e + 7, g_tick_force, sizeof g_tick_force);
    e[10] = (double)g_tick_force_sets;
    e[11] = 0.0;
    pthread_mutex_unlock(&g_mu);
    atomic_store_explicit(&g_log_n, n + 1, memory_order_release);
}

static void *scheduler_main(void *arg) {
    (void)arg;
    if (g_rt_prio > 0) {
        struct sched_param sp = {.sched_priority = g_rt_prio};
        (void)pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);  /* may be refused */
    }
    {
        int policy;
        struct sched_param sp;
        g_rt_state = pthread_getschedparam(pthread_self(), &policy, &sp) == 0
                     && policy == SCHED_FIFO;
    }
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    while (!g_stop) {
        next.tv_nsec += 1000000L;            /* 1 kHz */
        if (next.tv_nsec >= 1000000000L) { next.tv_sec++; next.tv_nsec -= 1000000000L; }
        double t_start = now_s();
        pthread_mutex_lock(&g_mu);
        g_tick_pos_t = g_tick_force_t = NAN;
        g_tick_force_sets = 0;
        pthread_mutex_unlock(&g_mu);
        for (int i = 0; i < MAX_CALLBACKS; i++) {
            HDSchedulerCallback cb;
            void *data;
            pthread_mutex_lock(&g_mu);
            cb = g_cb[i];
            data = g_cb_data[i];
            pthread_mutex_unlock(&g_mu);
            if (cb == NULL) continue;
            if (cb(data) == HD_CALLBACK_DONE) {
                pthread_mutex_lock(&g_mu);
                if (g_cb[i] == cb) g_cb[i] = NULL;
                pthread_mutex_unlock(&g_mu);
            }
        }
        log_tick(t_start);
        g_ticks++;
        g_in_frame = 0;   /* a callback that forgot hdEndFrame does not poison the next tick */
        long spin = atomic_load_explicit(&g_spin_ns, memory_order_relaxed);
        struct timespec wake = next;
        wake.tv_nsec -= spin;
        while (wake.tv_nsec < 0) { wake.tv_sec--; wake.tv_nsec += 1000000000L; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &wake, NULL);
        while (spin > 0) {   /* busy tail: on time however late the idle CPU wakes */
            struct timespec now;
            clock_gettime(CLOCK_MONOTONIC, &now);
            if (now.tv_sec > next.tv_sec
                || (now.tv_sec == next.tv_sec && now.tv_nsec >= next.tv_nsec)) break;
        }
    }
    return NULL;
}

HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, HDushort prio) {
    (void)prio;
    pthread_mutex_lock(&g_mu);
    for (int i = 0; i < MAX_CALLBACKS; i++) {
        if (g_cb[i] == NULL) {
            g_cb[i] = cb;
            g_cb_data[i] = data;
            pthread_mutex_unlock(&g_mu);
            return (HDSchedulerHandle)(i + 1);
        }
    }
    pthread_mutex_unlock(&g_mu);
    set_error(HD_SCHEDULER_FULL);
    return 0;
}

void hdUnschedule(HDSchedulerHandle h) {
    pthread_mutex_lock(&g_mu);
    if (h >= 1 && h <= MAX_CALLBACKS) g_cb[h - 1] = NULL; else set_error(HD_INVALID_OPERATION);
    pthread_mutex_unlock(&g_mu);
}

void hdStartScheduler(void) {
    if (g_thread_running) return;
    g_stop = 0;
    if (pthread_create(&g_thread, NULL, scheduler_main, NULL) != 0) {
        set_error(HD_INVALID_OPERATION);
        return;
    }
    g_thread_running = 1;
}

void hdStopScheduler(void) {
    if (!g_thread_running) return;
    g_stop = 1;
    pthread_join(g_thread, NULL);
    g_thread_running = 0;
}

/* ------------------------------------------------------------ test-only calls */

void fake_hd_script(const double p0[3], const double amp[3], const double freq_hz[3]) {
    pthread_mutex_lock(&g_mu);
    memcpy(g_p0, p0, sizeof g_p0);
    memcpy(g_amp, amp, sizeof g_amp);
    memcpy(g_freq_hz, freq_hz, sizeof g_freq_hz);
    g_square = 0;
    g_t0 = now_s();
    pthread_mutex_unlock(&g_mu);
}

void fake_hd_set_position(double x, double y, double z) {
    double p0[3] = {x, y, z}, zero[3] = {0, 0, 0};
    fake_hd_script(p0, zero, zero);
}

void fake_hd_square(const double a[3], const double b[3], double half_period_s) {
    pthread_mutex_lock(&g_mu);
    memcpy(g_sq_a, a, sizeof g_sq_a);
    memcpy(g_sq_b, b, sizeof g_sq_b);
    g_sq_half_s = half_period_s > 0 ? half_period_s : 1.0;
    g_square = 1;
    g_t0 = now_s();
    pthread_mutex_unlock(&g_mu);
}

void fake_hd_set_realtime(int prio) { g_rt_prio = prio; }
void fake_hd_set_spin(double seconds) {
    atomic_store(&g_spin_ns, seconds > 0 && seconds < 1e-3 ? (long)(seconds * 1e9) : 0L);
}

int fake_hd_realtime(void) { return g_rt_state; }

int fake_hd_log_start(long capacity) {
    if (g_thread_running || capacity < 1) return -1;   /* call before hdStartScheduler */
    free(g_log);
    g_log = malloc((size_t)capacity * FAKE_HD_LOG_FIELDS * sizeof(double));
    g_log_cap = g_log ? capacity : 0;
    if (g_log) memset(g_log, 0, (size_t)capacity * FAKE_HD_LOG_FIELDS * sizeof(double));  /* no page faults later */
    atomic_store(&g_log_n, 0);
    return g_log ? 0 : -1;
}

long fake_hd_log_read(double *out, long max) {
    long n = atomic_load_explicit(&g_log_n, memory_order_acquire);
    if (n > max) n = max;
    if (n > 0) memcpy(out, g_log, (size_t)n * FAKE_HD_LOG_FIELDS * sizeof(double));
    return n;
}

void fake_hd_log_stop(void) {
    if (g_thread_running) return;
    free(g_log);
    g_log = NULL;
    g_log_cap = 0;
    atomic_store(&g_log_n, 0);
}

void fake_hd_set_buttons(int buttons) { g_buttons = buttons; }

void fake_hd_force(double out[3]) {
    pthread_mutex_lock(&g_mu);
    memcpy(out, g_force, sizeof g_force);
    pthread_mutex_unlock(&g_mu);
}

/* out: ticks, force sets, max |force|, non-finite forces, force output enabled */
void fake_hd_stats(double out[5]) {
    pthread_mutex_lock(&g_mu);
    out[0] = (double)g_ticks;
    out[1] = (double)g_force_count;
    out[2] = g_force_max_norm;
    out[3] = (double)g_nonfinite;
    out[4] = (double)g_force_enabled;
    pthread_mutex_unlock(&g_mu);
}

void fake_hd_inject_error(unsigned int code) {
    pthread_mutex_lock(&g_mu);
    g_inject = code;
    pthread_mutex_unlock(&g_mu);
}

void fake_hd_fail_init(int fail) { g_fail_init = fail; }

void fake_hd_reset(void) {
    pthread_mutex_lock(&g_mu);
    memset(g_force, 0, sizeof g_force);
    g_force_count = g_ticks = g_nonfinite = 0;
    g_force_max_norm = 0.0;
    g_inject = HD_SUCCESS;
    g_error = HD_SUCCESS;
    pthread_mutex_unlock(&g_mu);
}
