/* A stand-in for Sensel's libsensel.so, for the sensel-ffi tests: the same
 * entry points and struct layouts (written from sensel.h's declarations),
 * one 105x185 pad whose cell (r, c) of frame k reads 1000*k + r*185 + c
 * (small enough to stay exact in f32 for a few frames), and every third
 * frame reporting 2 lost. FAKE_SENSEL_DEVICES=0 lists no device;
 * FAKE_SENSEL_FAIL_READ=N fails the N-th senselReadSensor. */
#include <stdlib.h>
#include <string.h>

typedef struct { unsigned char max_contacts; unsigned short num_rows, num_cols; float width, height; } Info;
typedef struct { unsigned char content_bit_mask; int lost_frame_count; unsigned char n_contacts;
                 void *contacts; float *force_array; unsigned char *labels_array; void *accel_data; } Frame;
typedef struct { unsigned char idx; unsigned char serial_num[64]; unsigned char com_port[64]; } DevId;
typedef struct { unsigned char num_devices; DevId devices[16]; } DevList;

enum { ROWS = 105, COLS = 185 };
static int frames, reads, pending, scanning, content;

static int env_int(const char *k, int dflt) { const char *v = getenv(k); return v ? atoi(v) : dflt; }

int senselGetDeviceList(DevList *l) {
    memset(l, 0, sizeof *l);
    l->num_devices = (unsigned char)env_int("FAKE_SENSEL_DEVICES", 1);
    l->devices[0].idx = 7;
    strcpy((char *)l->devices[0].com_port, "/dev/ttyACM0");
    return 0;
}
int senselOpenDeviceByID(void **h, unsigned char idx) { if (idx != 7) return -1; *h = malloc(1); return 0; }
int senselGetSensorInfo(void *h, Info *i) { (void)h; i->max_contacts = 16; i->num_rows = ROWS; i->num_cols = COLS; i->width = 230.0f; i->height = 130.0f; return 0; }
int senselSetFrameContent(void *h, unsigned char c) { (void)h; content = c; return 0; }
int senselAllocateFrameData(void *h, Frame **f) {
    (void)h; *f = calloc(1, sizeof(Frame));
    (*f)->force_array = calloc(ROWS * COLS, sizeof(float));
    return 0;
}
int senselFreeFrameData(void *h, Frame *f) { (void)h; free(f->force_array); free(f); return 0; }
int senselStartScanning(void *h) { (void)h; scanning = 1; return 0; }
int senselStopScanning(void *h) { (void)h; scanning = 0; return 0; }
int senselReadSensor(void *h) {
    (void)h;
    if (++reads == env_int("FAKE_SENSEL_FAIL_READ", -1)) return -1;
    pending = scanning ? 1 : 0;
    return 0;
}
int senselGetNumAvailableFrames(void *h, unsigned int *n) { (void)h; *n = pending; return 0; }
int senselGetFrame(void *h, Frame *f) {
    (void)h;
    if (!pending) return -1;
    pending = 0;
    frames++;
    f->content_bit_mask = (unsigned char)content;
    f->lost_frame_count = frames % 3 == 0 ? 2 : 0;
    for (int r = 0; r < ROWS; r++)
        for (int c = 0; c < COLS; c++)
            f->force_array[c + r * COLS] = (float)(1000 * frames + r * COLS + c);
    return 0;
}
int senselClose(void *h) { free(h); return 0; }

/* The C compiler's view of the layouts, for the Rust side to compare with. */
#include <stddef.h>
size_t fake_layout(int i) {
    switch (i) {
    case 0: return sizeof(Info);
    case 1: return offsetof(Info, width);
    case 2: return sizeof(Frame);
    case 3: return offsetof(Frame, force_array);
    case 4: return sizeof(DevId);
    case 5: return sizeof(DevList);
    default: return 0;
    }
}
