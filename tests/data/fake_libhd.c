/* A stand-in libHD for the tests: exports the HD API functions teletune's binding calls and
 * simulates up to four 3-joint devices (joint inertia 1e-3 kg m^2, damping 0.01 N m s/rad),
 * opened by name, with a current device (hdInitDevice makes the new one current,
 * hdMakeCurrentDevice changes it; hdGet/hdSet/hdEnable/hdDisable/hdCheckCalibration act on it,
 * and a frame begun on another device than the current one is counted and refused with
 * HD_INVALID_OPERATION), and a scheduler thread calling the registered callbacks every
 * millisecond. It models the frame rules (HD_ILLEGAL_BEGIN / HD_ILLEGAL_END), the calibration
 * states (OK, needs update, needs manual input: the inkwell) and the supported calibration
 * styles, force output that can be turned off, the motor temperatures (HD_MOTOR_TEMPERATURE,
 * or HD_INVALID_ENUM for a device without them), an optional watchdog (a callback call that
 * lasts longer than FAKE_HD_WATCHDOG_MS turns every device's forces off and pushes
 * HD_FORCE_ERROR, as a stalled servo loop does to a real device), and records the largest
 * torque each joint was sent. HD_CURRENT_POSITION [mm] is the Omni model's forward kinematics
 * (2.46) x 1000 plus FAKE_HD_POSITION_OFFSET ("x,y,z" mm), with theta_1 negated when
 * FAKE_HD_FLIP_Q0 is set (a device whose sign differs); FAKE_HD_WANDER=A [rad] moves the
 * joints along slow sines of amplitude A until the first torque is sent or FAKE_HD_WANDER_S
 * seconds have passed since the device's first frame (a user moving the stylus, who then
 * lets go).
 * Test hooks (fake_*) inject errors and states and read what the
 * binding did; those without a device index act on the first device (the default one).
 * Built by tests/conftest.py with gcc. */
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

typedef unsigned int HHD;
typedef unsigned int HDCallbackCode;
typedef HDCallbackCode (*HDSchedulerCallback)(void *);
typedef struct { unsigned int errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;

#define MAXCB 8
#define MAXDEV 4
typedef struct {
    char name[64];
    int used;
    double q[3], qd[3], torque_mNm[3], committed_mNm[3], max_joint_mNm[3], temperature[3];
    double max_abs_mNm;
    int in_frame, frames, enabled_caps[8], ncaps;
    unsigned int calibration, last_style; /* 0x5000 OK, 0x5001 needs update, 0x5002 needs manual input */
    int styles, updates, has_temperature;
    double grip[3];
    int gripped, touched; /* touched: a torque was sent (the wandering hand lets go) */
    double t_first_ms;    /* CLOCK_MONOTONIC of the first frame [ms] */
    long long t_last_torque_ns; /* CLOCK_MONOTONIC of the last frame that committed a non-zero torque [ns] */
} device;

static device devs[MAXDEV];
static int cur = 0;
static HDSchedulerCallback cbs[MAXCB];
static void *cbdata[MAXCB];
static int ncb_active = 0;
static pthread_t thr;
static volatile int running = 0;
static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;
static unsigned int errs[64];
static int nerr = 0;
static int disable_device_calls = 0, schedule_priority = -1, mismatches = 0, watchdog_trips = 0;

static void push(unsigned int code) { if (nerr < 64) errs[nerr++] = code; }
static void init_device(device *d, const char *name) {
    memset(d, 0, sizeof *d);
    snprintf(d->name, sizeof d->name, "%s", name);
    d->used = 1;
    d->q[0] = 0.1; d->q[1] = 0.2; d->q[2] = 0.3;
    char key[96]; /* FAKE_HD_ANGLES_<name>="a,b,c": where that device starts [rad] */
    snprintf(key, sizeof key, "FAKE_HD_ANGLES_%s", name);
    const char *start = getenv(key);
    if (start) sscanf(start, "%lf,%lf,%lf", &d->q[0], &d->q[1], &d->q[2]);
    const char *cal = getenv("FAKE_HD_CALIBRATION"); /* a device that starts in another state */
    d->calibration = cal ? (unsigned int)strtoul(cal, 0, 0) : 0x5000;
    d->styles = 4; /* HD_CALIBRATION_INKWELL */
    d->has_temperature = 1;
    for (int i = 0; i < 3; i++) d->temperature[i] = 0.2 + 0.1 * i;
}
static device *dev0(void) { if (!devs[0].used) init_device(&devs[0], "Default PHANToM"); return &devs[0]; }
static device *dv(int i) { return (i >= 0 && i < MAXDEV && devs[i].used) ? &devs[i] : dev0(); }
static int enabled(device *d, unsigned int cap) { for (int i = 0; i < d->ncaps; i++) if (d->enabled_caps[i] == (int)cap) return 1; return 0; }
static void disable_cap(device *d, unsigned int cap) {
    for (int i = 0; i < d->ncaps; i++) if (d->enabled_caps[i] == (int)cap) { d->enabled_caps[i] = d->enabled_caps[--d->ncaps]; return; }
}

/* -- test hooks ---------------------------------------------------------------------------- */
void fake_push_error(unsigned int code) { pthread_mutex_lock(&mu); push(code); pthread_mutex_unlock(&mu); }
int fake_active_callbacks(void) { return ncb_active; }
int fake_frames(void) { return dev0()->frames; }
int fake_dev_frames(int i) { return dv(i)->frames; }
int fake_scheduler_running(void) { return running; }
void fake_dev_last_torque(int i, double *out) { pthread_mutex_lock(&mu); memcpy(out, dv(i)->torque_mNm, 3 * sizeof(double)); pthread_mutex_unlock(&mu); }
void fake_last_torque(double *out) { fake_dev_last_torque(0, out); }
void fake_dev_set_angles(int i, const double *in) {
    pthread_mutex_lock(&mu); memcpy(dv(i)->q, in, 3 * sizeof(double)); memset(dv(i)->qd, 0, 3 * sizeof(double)); pthread_mutex_unlock(&mu);
}
void fake_set_angles(const double *in) { fake_dev_set_angles(0, in); }
int fake_dev_enabled(int i, unsigned int cap) { return enabled(dv(i), cap); }
int fake_enabled(unsigned int cap) { return enabled(dev0(), cap); }
void fake_set_calibration(unsigned int status, int supported_styles) {
    pthread_mutex_lock(&mu);
    device *d = dev0();
    d->calibration = status; d->styles = supported_styles; d->updates = 0; d->last_style = 0;
    pthread_mutex_unlock(&mu);
}
int fake_calibration_updates(void) { return dev0()->updates; }
unsigned int fake_last_style(void) { return dev0()->last_style; }
int fake_disable_device_calls(void) { return disable_device_calls; }
int fake_schedule_priority(void) { return schedule_priority; }
int fake_in_frame(void) { return dev0()->in_frame; }
void fake_max_joint_torque(double *out) { pthread_mutex_lock(&mu); memcpy(out, dev0()->max_joint_mNm, 3 * sizeof(double)); pthread_mutex_unlock(&mu); }
void fake_reset_max(void) { pthread_mutex_lock(&mu); memset(dev0()->max_joint_mNm, 0, 3 * sizeof(double)); pthread_mutex_unlock(&mu); }
int fake_current_mismatches(void) { return mismatches; }
int fake_watchdog_trips(void) { return watchdog_trips; }
void fake_reset_watchdog(void) { watchdog_trips = 0; }
int fake_device_index(const char *name) { for (int i = 0; i < MAXDEV; i++) if (devs[i].used && strcmp(devs[i].name, name) == 0) return i; return -1; }
void fake_set_temperature(const double *in, int available) {
    pthread_mutex_lock(&mu); memcpy(dev0()->temperature, in, 3 * sizeof(double)); dev0()->has_temperature = available; pthread_mutex_unlock(&mu);
}

/* -- the HD API ------------------------------------------------------------------------------ */
HHD hdInitDevice(const char *name) {
    if (name && strcmp(name, "missing") == 0) { fake_push_error(0x0300); return 0xFFFFFFFFu; } /* HD_DEVICE_FAULT */
    pthread_mutex_lock(&mu);
    int found = -1;
    if (!name || !*name || strcmp(name, "Default PHANToM") == 0) { dev0(); found = 0; }
    for (int i = 0; found < 0 && i < MAXDEV; i++) if (devs[i].used && strcmp(devs[i].name, name) == 0) found = i;
    for (int i = 1; found < 0 && i < MAXDEV; i++) if (!devs[i].used) { init_device(&devs[i], name); found = i; }
    if (found < 0) { push(0x0300); pthread_mutex_unlock(&mu); return 0xFFFFFFFFu; }
    cur = found;
    pthread_mutex_unlock(&mu);
    return (HHD)(found + 1);
}
void hdDisableDevice(HHD h) { (void)h; disable_device_calls++; }
void hdMakeCurrentDevice(HHD h) { if (h >= 1 && h <= MAXDEV && devs[h - 1].used) cur = (int)h - 1; else fake_push_error(0x0104); }
HDErrorInfo hdGetError(void) {
    HDErrorInfo e = {0, 0, (HHD)(cur + 1)};
    pthread_mutex_lock(&mu);
    if (nerr > 0) { e.errorCode = errs[0]; memmove(errs, errs + 1, (size_t)(--nerr) * sizeof errs[0]); e.internalErrorCode = 7; }
    pthread_mutex_unlock(&mu);
    return e;
}
const char *hdGetErrorString(unsigned int code) { (void)code; return "fake error"; }
void hdEnable(unsigned int cap) { device *d = dv(cur); if (!enabled(d, cap) && d->ncaps < 8) d->enabled_caps[d->ncaps++] = (int)cap; }
void hdDisable(unsigned int cap) { disable_cap(dv(cur), cap); }
unsigned int hdCheckCalibration(void) { return dv(cur)->calibration; }
void hdUpdateCalibration(unsigned int style) {
    pthread_mutex_lock(&mu);
    device *d = dv(cur);
    d->last_style = style;
    d->updates++;
    if (d->calibration == 0x5001 && (style & (unsigned int)d->styles)) d->calibration = 0x5000; /* an update the device supports */
    pthread_mutex_unlock(&mu);
}
void hdGetIntegerv(unsigned int pname, int *out) {
    pthread_mutex_lock(&mu);
    if (pname == 0x2555) *out = dv(cur)->styles; else push(0x0100); /* HD_CALIBRATION_STYLE, else HD_INVALID_ENUM */
    pthread_mutex_unlock(&mu);
}

static double now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return 1e3 * (double)ts.tv_sec + 1e-6 * (double)ts.tv_nsec;
}

static void *loop(void *arg) {
    (void)arg;
    const char *wd = getenv("FAKE_HD_WATCHDOG_MS");
    double watchdog_ms = wd ? atof(wd) : 0.0;
    /* a 1 kHz servo clock on absolute deadlines (a relative usleep overshoots on a loaded host:
       1213 frames in 3 s were seen); after a stall of over 50 ms it starts again from now
       instead of running the missed frames back to back */
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    while (running) {
        next.tv_nsec += 1000000L;
        if (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
        {
            struct timespec now;
            clock_gettime(CLOCK_MONOTONIC, &now);
            double behind = (now.tv_sec - next.tv_sec) * 1e3 + (now.tv_nsec - next.tv_nsec) * 1e-6;
            if (behind > 50.0) next = now;
            else clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, 0);
        }
        for (int i = 0; i < MAXCB; i++) {
            HDSchedulerCallback cb = cbs[i];
            if (!cb) continue;
            double t0 = now_ms();
            HDCallbackCode r = cb(cbdata[i]);
            if (watchdog_ms > 0 && now_ms() - t0 > watchdog_ms) { /* a stalled servo loop: forces off */
                pthread_mutex_lock(&mu);
                watchdog_trips++;
                for (int d = 0; d < MAXDEV; d++) if (devs[d].used) disable_cap(&devs[d], 0x4000);
                push(0x0204); /* HD_FORCE_ERROR */
                pthread_mutex_unlock(&mu);
            }
            if (r == 0 && cbs[i] == cb) { cbs[i] = 0; ncb_active--; }
        }
    }
    return 0;
}
void hdStartScheduler(void) { if (!running) { running = 1; pthread_create(&thr, 0, loop, 0); } }
void hdStopScheduler(void) {
    if (running) { running = 0; pthread_join(thr, 0); }
    /* FAKE_HD_LOG=PATH: what the first device was last sent by a frame, the largest torque it
       was ever sent, its frame count and the CLOCK_MONOTONIC time [ns] of its last frame that
       committed a non-zero torque (0: none), written when the scheduler stops; then one line per
       other device opened: its name, the same numbers, and the count of frames begun on a
       device that was not the current one */
    const char *log = getenv("FAKE_HD_LOG");
    if (log) {
        FILE *fh = fopen(log, "w");
        device *d = dev0();
        if (fh) {
            fprintf(fh, "%.17g %.17g %.17g %.17g %d %lld\n", d->committed_mNm[0], d->committed_mNm[1], d->committed_mNm[2],
                    d->max_abs_mNm, d->frames, d->t_last_torque_ns);
            for (int i = 1; i < MAXDEV; i++) {
                device *e = &devs[i];
                if (e->used)
                    fprintf(fh, "%s %.17g %.17g %.17g %.17g %d %d\n", e->name, e->committed_mNm[0], e->committed_mNm[1],
                            e->committed_mNm[2], e->max_abs_mNm, e->frames, mismatches);
            }
            fclose(fh);
        }
    }
}
unsigned long hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, unsigned short prio) {
    schedule_priority = prio;
    for (int i = 0; i < MAXCB; i++) if (!cbs[i]) { cbdata[i] = data; cbs[i] = cb; ncb_active++; return (unsigned long)(i + 1); }
    fake_push_error(0x0501); /* HD_SCHEDULER_FULL */
    return 0;
}
static int stale_unschedules = 0; /* hdUnschedule of a handle that is not scheduled (any more) */
int fake_stale_unschedules(void) { return stale_unschedules; }
void hdUnschedule(unsigned long h) {
    if (h >= 1 && h <= MAXCB && cbs[h - 1]) { cbs[h - 1] = 0; ncb_active--; }
    else stale_unschedules++;
}
void hdBeginFrame(HHD h) {
    device *d = dv(cur);
    if ((int)h - 1 != cur) { /* a frame on a device that is not the current one */
        pthread_mutex_lock(&mu); mismatches++; push(0x0102); pthread_mutex_unlock(&mu); /* HD_INVALID_OPERATION */
    }
    if (d->in_frame) fake_push_error(0x0400);
    d->in_frame = 1;
}
void hdEndFrame(HHD h) {
    (void)h;
    device *d = dv(cur);
    if (!d->in_frame) fake_push_error(0x0401);
    d->in_frame = 0;
    pthread_mutex_lock(&mu);
    int forces = enabled(d, 0x4000); /* HD_FORCE_OUTPUT off: the motors get nothing */
    int nonzero = 0;
    for (int i = 0; i < 3; i++) { /* the frame commits the torque */
        if (!forces) d->torque_mNm[i] = 0.0;
        d->committed_mNm[i] = d->torque_mNm[i];
        if (d->torque_mNm[i] != 0.0) nonzero = 1;
        if (fabs(d->torque_mNm[i]) > d->max_joint_mNm[i]) d->max_joint_mNm[i] = fabs(d->torque_mNm[i]);
        if (fabs(d->torque_mNm[i]) > d->max_abs_mNm) d->max_abs_mNm = fabs(d->torque_mNm[i]);
    }
    if (nonzero) {
        struct timespec ts;
        clock_gettime(CLOCK_MONOTONIC, &ts);
        d->t_last_torque_ns = 1000000000LL * (long long)ts.tv_sec + (long long)ts.tv_nsec;
    }
    /* FAKE_HD_HAND=K [N m/rad]: a hand holding the stylus where it was at the first frame,
       a spring K with critical damping on each joint (what a user's grip does) */
    const char *hand = getenv("FAKE_HD_HAND");
    double k_hand = hand ? atof(hand) : 0.0;
    if (k_hand > 0 && !d->gripped) { memcpy(d->grip, d->q, sizeof d->q); d->gripped = 1; }
    const char *wander = getenv("FAKE_HD_WANDER");
    double amp = wander ? atof(wander) : 0.0;
    const char *wander_s = getenv("FAKE_HD_WANDER_S");
    if (d->frames == 0) d->t_first_ms = now_ms();
    if (wander_s && now_ms() - d->t_first_ms >= 1000.0 * atof(wander_s)) d->touched = 1; /* wall time: a hand's */
    if (fabs(d->torque_mNm[0]) + fabs(d->torque_mNm[1]) + fabs(d->torque_mNm[2]) > 0.0) d->touched = 1;
    if (amp > 0 && !d->touched) { /* the user's hand: slow sines about the first pose, 0.3-0.7 Hz */
        static const double base[3] = {0.1, 0.9, 0.4};
        double t = 1e-3 * d->frames;
        for (int i = 0; i < 3; i++) { d->q[i] = base[i] + amp * sin(2 * M_PI * (0.3 + 0.2 * i) * t + i); d->qd[i] = 0.0; }
    } else for (int i = 0; i < 3; i++) { /* 1 ms of the simulated joints */
        double t_hand = k_hand > 0 ? -k_hand * (d->q[i] - d->grip[i]) - 2.0 * sqrt(k_hand * 1e-3) * d->qd[i] : 0.0;
        double acc = (d->torque_mNm[i] * 1e-3 + t_hand - 0.01 * d->qd[i]) / 1e-3;
        d->qd[i] += 1e-3 * acc;
        d->q[i] += 1e-3 * d->qd[i];
    }
    d->frames++;
    { /* FAKE_HD_ERROR_AFTER=N [FAKE_HD_ERROR_CODE=0x0302]: one device error after N frames */
        static int fired = 0;
        const char *after = getenv("FAKE_HD_ERROR_AFTER");
        if (after && !fired && d->frames >= atoi(after)) {
            const char *code = getenv("FAKE_HD_ERROR_CODE");
            push(code ? (unsigned int)strtoul(code, 0, 0) : 0x0302u);
            fired = 1;
        }
    }
    pthread_mutex_unlock(&mu);
}
void hdGetDoublev(unsigned int pname, double *out) {
    pthread_mutex_lock(&mu);
    device *d = dv(cur);
    if (pname == 0x2100) memcpy(out, d->q, sizeof d->q);
    else if (pname == 0x2605 && d->has_temperature) memcpy(out, d->temperature, sizeof d->temperature);
    else if (pname == 0x2050) { /* (2.46) with l1 = l2 = 0.133, ly = 0.023, lz = 0.168 m, in mm */
        const char *flip = getenv("FAKE_HD_FLIP_Q0"), *off = getenv("FAKE_HD_POSITION_OFFSET");
        double q0 = flip ? -d->q[0] : d->q[0], c[3] = {0, 0, 0};
        if (off) sscanf(off, "%lf,%lf,%lf", &c[0], &c[1], &c[2]);
        double t0 = 0.133 * cos(d->q[1]) + 0.133 * sin(d->q[2]);
        out[0] = 1e3 * (-t0 * sin(q0)) + c[0];
        out[1] = 1e3 * (0.133 * sin(d->q[1]) - 0.133 * cos(d->q[2]) + 0.023) + c[1];
        out[2] = 1e3 * (-0.168 + t0 * cos(q0)) + c[2];
    }
    else push(0x0100); /* HD_INVALID_ENUM */
    pthread_mutex_unlock(&mu);
}
void hdSetDoublev(unsigned int pname, const double *in) {
    pthread_mutex_lock(&mu);
    if (pname == 0x2703) memcpy(dv(cur)->torque_mNm, in, 3 * sizeof(double)); else push(0x0100);
    pthread_mutex_unlock(&mu);
}
