/* A stand-in libHD for the tests: exports the HD API functions teletune's binding calls and
 * simulates a 3-joint device (joint inertia 1e-3 kg m^2, damping 0.01 N m s/rad), with a
 * scheduler thread calling the registered callbacks every millisecond. It models the frame
 * rules (HD_ILLEGAL_BEGIN / HD_ILLEGAL_END), the calibration states (OK, needs update, needs
 * manual input: the inkwell) and the supported calibration styles, force output that can be
 * turned off, and records the largest torque each joint was sent. Test hooks (fake_*) inject
 * errors and states and read what the binding did. Built by tests/conftest.py with gcc. */
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

typedef unsigned int HHD;
typedef unsigned int HDCallbackCode;
typedef HDCallbackCode (*HDSchedulerCallback)(void *);
typedef struct { unsigned int errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;

#define MAXCB 8
static HDSchedulerCallback cbs[MAXCB];
static void *cbdata[MAXCB];
static int ncb_active = 0;
static pthread_t thr;
static volatile int running = 0;
static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;
static unsigned int errs[64];
static int nerr = 0;
static double q[3] = {0.1, 0.2, 0.3}, qd[3] = {0, 0, 0}, torque_mNm[3] = {0, 0, 0};
static int in_frame = 0, frames = 0, enabled_caps[8], ncaps = 0;
/* calibration: 0x5000 OK, 0x5001 needs update, 0x5002 needs manual input (the inkwell) */
static unsigned int calibration = 0x5000, last_style = 0;
static int styles = 4 /* HD_CALIBRATION_INKWELL */, updates = 0, disable_device_calls = 0, schedule_priority = -1;
static double max_joint_mNm[3] = {0, 0, 0};

static void push(unsigned int code) { if (nerr < 64) errs[nerr++] = code; }
void fake_push_error(unsigned int code) { pthread_mutex_lock(&mu); push(code); pthread_mutex_unlock(&mu); }
int fake_active_callbacks(void) { return ncb_active; }
int fake_frames(void) { return frames; }
int fake_scheduler_running(void) { return running; }
void fake_last_torque(double *out) { pthread_mutex_lock(&mu); memcpy(out, torque_mNm, sizeof torque_mNm); pthread_mutex_unlock(&mu); }
void fake_set_angles(const double *in) { pthread_mutex_lock(&mu); memcpy(q, in, sizeof q); memset(qd, 0, sizeof qd); pthread_mutex_unlock(&mu); }
int fake_enabled(unsigned int cap) { for (int i = 0; i < ncaps; i++) if (enabled_caps[i] == (int)cap) return 1; return 0; }
void fake_set_calibration(unsigned int status, int supported_styles) {
    pthread_mutex_lock(&mu); calibration = status; styles = supported_styles; updates = 0; last_style = 0;
    pthread_mutex_unlock(&mu);
}
int fake_calibration_updates(void) { return updates; }
unsigned int fake_last_style(void) { return last_style; }
int fake_disable_device_calls(void) { return disable_device_calls; }
int fake_schedule_priority(void) { return schedule_priority; }
int fake_in_frame(void) { return in_frame; }
void fake_max_joint_torque(double *out) { pthread_mutex_lock(&mu); memcpy(out, max_joint_mNm, sizeof max_joint_mNm); pthread_mutex_unlock(&mu); }
void fake_reset_max(void) { pthread_mutex_lock(&mu); memset(max_joint_mNm, 0, sizeof max_joint_mNm); pthread_mutex_unlock(&mu); }

HHD hdInitDevice(const char *name) {
    if (name && strcmp(name, "missing") == 0) { fake_push_error(0x0300); return 0xFFFFFFFFu; } /* HD_DEVICE_FAULT */
    return 1;
}
void hdDisableDevice(HHD h) { (void)h; disable_device_calls++; }
void hdMakeCurrentDevice(HHD h) { (void)h; }
HDErrorInfo hdGetError(void) {
    HDErrorInfo e = {0, 0, 1};
    pthread_mutex_lock(&mu);
    if (nerr > 0) { e.errorCode = errs[0]; memmove(errs, errs + 1, (size_t)(--nerr) * sizeof errs[0]); e.internalErrorCode = 7; }
    pthread_mutex_unlock(&mu);
    return e;
}
const char *hdGetErrorString(unsigned int code) { (void)code; return "fake error"; }
void hdEnable(unsigned int cap) { if (!fake_enabled(cap) && ncaps < 8) enabled_caps[ncaps++] = (int)cap; }
void hdDisable(unsigned int cap) {
    for (int i = 0; i < ncaps; i++) if (enabled_caps[i] == (int)cap) { enabled_caps[i] = enabled_caps[--ncaps]; return; }
}
unsigned int hdCheckCalibration(void) { return calibration; }
void hdUpdateCalibration(unsigned int style) {
    pthread_mutex_lock(&mu);
    last_style = style;
    updates++;
    if (calibration == 0x5001 && (style & (unsigned int)styles)) calibration = 0x5000; /* an update the device supports */
    pthread_mutex_unlock(&mu);
}
void hdGetIntegerv(unsigned int pname, int *out) {
    pthread_mutex_lock(&mu);
    if (pname == 0x2555) *out = styles; else push(0x0100); /* HD_CALIBRATION_STYLE, else HD_INVALID_ENUM */
    pthread_mutex_unlock(&mu);
}

static void *loop(void *arg) {
    (void)arg;
    while (running) {
        for (int i = 0; i < MAXCB; i++) {
            HDSchedulerCallback cb = cbs[i];
            if (cb && cb(cbdata[i]) == 0) { cbs[i] = 0; ncb_active--; }
        }
        usleep(1000);
    }
    return 0;
}
void hdStartScheduler(void) { if (!running) { running = 1; pthread_create(&thr, 0, loop, 0); } }
static double committed_mNm[3] = {0, 0, 0}, max_abs_mNm = 0;
void hdStopScheduler(void) {
    if (running) { running = 0; pthread_join(thr, 0); }
    /* FAKE_HD_LOG=PATH: what the device was last sent by a frame, the largest torque it was
       ever sent, and the frame count, written when the scheduler stops */
    const char *log = getenv("FAKE_HD_LOG");
    if (log) {
        FILE *fh = fopen(log, "w");
        if (fh) {
            fprintf(fh, "%.17g %.17g %.17g %.17g %d\n", committed_mNm[0], committed_mNm[1], committed_mNm[2], max_abs_mNm, frames);
            fclose(fh);
        }
    }
}
unsigned long hdScheduleAsynchronous(HDSchedulerCallback cb, void *data, unsigned short prio) {
    schedule_priority = prio;
    for (int i = 0; i < MAXCB; i++) if (!cbs[i]) { cbs[i] = cb; cbdata[i] = data; ncb_active++; return (unsigned long)(i + 1); }
    fake_push_error(0x0501); /* HD_SCHEDULER_FULL */
    return 0;
}
void hdUnschedule(unsigned long h) { if (h >= 1 && h <= MAXCB && cbs[h - 1]) { cbs[h - 1] = 0; ncb_active--; } }
void hdBeginFrame(HHD h) { (void)h; if (in_frame) fake_push_error(0x0400); in_frame = 1; }
void hdEndFrame(HHD h) {
    (void)h;
    if (!in_frame) fake_push_error(0x0401);
    in_frame = 0;
    pthread_mutex_lock(&mu);
    int forces = fake_enabled(0x4000); /* HD_FORCE_OUTPUT off: the motors get nothing */
    for (int i = 0; i < 3; i++) { /* the frame commits the torque */
        if (!forces) torque_mNm[i] = 0.0;
        committed_mNm[i] = torque_mNm[i];
        if (fabs(torque_mNm[i]) > max_joint_mNm[i]) max_joint_mNm[i] = fabs(torque_mNm[i]);
        if (torque_mNm[i] > max_abs_mNm) max_abs_mNm = torque_mNm[i];
        if (-torque_mNm[i] > max_abs_mNm) max_abs_mNm = -torque_mNm[i];
    }
    /* FAKE_HD_HAND=K [N m/rad]: a hand holding the stylus where it was at the first frame,
       a spring K with critical damping on each joint (what a user's grip does) */
    static double grip[3];
    static int gripped = 0;
    const char *hand = getenv("FAKE_HD_HAND");
    double k_hand = hand ? atof(hand) : 0.0;
    if (k_hand > 0 && !gripped) { memcpy(grip, q, sizeof q); gripped = 1; }
    for (int i = 0; i < 3; i++) { /* 1 ms of the simulated joints */
        double t_hand = k_hand > 0 ? -k_hand * (q[i] - grip[i]) - 2.0 * sqrt(k_hand * 1e-3) * qd[i] : 0.0;
        double acc = (torque_mNm[i] * 1e-3 + t_hand - 0.01 * qd[i]) / 1e-3;
        qd[i] += 1e-3 * acc;
        q[i] += 1e-3 * qd[i];
    }
    frames++;
    { /* FAKE_HD_ERROR_AFTER=N [FAKE_HD_ERROR_CODE=0x0302]: one device error after N frames */
        static int fired = 0;
        const char *after = getenv("FAKE_HD_ERROR_AFTER");
        if (after && !fired && frames >= atoi(after)) {
            const char *code = getenv("FAKE_HD_ERROR_CODE");
            push(code ? (unsigned int)strtoul(code, 0, 0) : 0x0302u);
            fired = 1;
        }
    }
    pthread_mutex_unlock(&mu);
}
void hdGetDoublev(unsigned int pname, double *out) {
    pthread_mutex_lock(&mu);
    if (pname == 0x2100) memcpy(out, q, sizeof q); else push(0x0100); /* HD_INVALID_ENUM */
    pthread_mutex_unlock(&mu);
}
void hdSetDoublev(unsigned int pname, const double *in) {
    pthread_mutex_lock(&mu);
    if (pname == 0x2703) memcpy(torque_mNm, in, sizeof torque_mNm); else push(0x0100);
    pthread_mutex_unlock(&mu);
}
